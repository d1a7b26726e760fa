//! A walk over a Parquet footer's Thrift (compact protocol) before the parquet crate decodes
//! it, so that a hostile footer cannot make the decoder allocate what it declares.
//!
//! Why: parquet 57.3's footer decoder calls `Vec::with_capacity` with each list's declared
//! length (`read_thrift_vec`), so a 10 KB file that declares a list of 2^31 elements asks
//! for gigabytes before one element is read (found by the fuzzer; the inputs are in
//! `fuzz/regressions/parquet/oom-*`). Every Thrift list, set or map element takes at least
//! one byte, and every string its declared length, so a declared size larger than the bytes
//! left is corrupt whatever the schema. This walk checks exactly that, knowing no Parquet
//! schema: valid Thrift always passes it, and what passes it decodes into vectors no longer
//! than the footer has bytes.

/// Nesting deeper than this is refused (Parquet's own footer nests about 6 deep; the parquet
/// crate refuses past 64 as well).
const MAX_DEPTH: usize = 64;

/// Compact-protocol type codes.
const BOOL_TRUE: u8 = 1;
const BOOL_FALSE: u8 = 2;
const BYTE: u8 = 3;
const I16: u8 = 4;
const I32: u8 = 5;
const I64: u8 = 6;
const DOUBLE: u8 = 7;
const BINARY: u8 = 8;
const LIST: u8 = 9;
const SET: u8 = 10;
const MAP: u8 = 11;
const STRUCT: u8 = 12;
const UUID: u8 = 13;

/// Check that `footer` (the Thrift `FileMetaData`, without the length and magic after it) is
/// one well-formed compact-protocol struct whose declared sizes fit in its bytes. The error
/// says what is wrong and at which byte.
pub(crate) fn check(footer: &[u8]) -> Result<(), String> {
    let mut walk = Walk {
        bytes: footer,
        at: 0,
    };
    walk.value(STRUCT, 0)
}

struct Walk<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Walk<'_> {
    fn left(&self) -> usize {
        self.bytes.len() - self.at
    }

    fn byte(&mut self) -> Result<u8, String> {
        let b = *self
            .bytes
            .get(self.at)
            .ok_or_else(|| format!("the footer's Thrift ends early, at byte {}", self.at))?;
        self.at += 1;
        Ok(b)
    }

    fn skip(&mut self, n: usize, what: &str) -> Result<(), String> {
        if n > self.left() {
            return Err(format!(
                "the footer's Thrift declares a {what} of {n} bytes at byte {} with {} left",
                self.at,
                self.left()
            ));
        }
        self.at += n;
        Ok(())
    }

    /// An unsigned LEB128 varint of at most 64 bits.
    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.byte()?;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!(
            "the footer's Thrift has a varint longer than 10 bytes before byte {}",
            self.at
        ))
    }

    /// A declared element count, which must fit in the bytes left (one byte per element at
    /// least).
    fn count(&mut self, n: u64, what: &str) -> Result<usize, String> {
        match usize::try_from(n) {
            Ok(n) if n <= self.left() => Ok(n),
            _ => Err(format!(
                "the footer's Thrift declares a {what} of {n} elements at byte {} with {} bytes left",
                self.at,
                self.left()
            )),
        }
    }

    fn value(&mut self, ty: u8, depth: usize) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(format!(
                "the footer's Thrift nests deeper than {MAX_DEPTH} at byte {}",
                self.at
            ));
        }
        match ty {
            // a bool field carries its value in the type; a bool list element is one byte
            BOOL_TRUE | BOOL_FALSE => Ok(()),
            BYTE => self.skip(1, "byte"),
            I16 | I32 | I64 => self.varint().map(drop),
            DOUBLE => self.skip(8, "double"),
            UUID => self.skip(16, "uuid"),
            BINARY => {
                let n = self.varint()?;
                let n = usize::try_from(n).unwrap_or(usize::MAX);
                self.skip(n, "string")
            }
            LIST | SET => {
                let head = self.byte()?;
                let elem = head & 0x0f;
                let n = match head >> 4 {
                    15 => self.varint()?,
                    short => u64::from(short),
                };
                let n = self.count(n, "list")?;
                for _ in 0..n {
                    if matches!(elem, BOOL_TRUE | BOOL_FALSE) {
                        self.skip(1, "bool")?;
                    } else {
                        self.value(elem, depth + 1)?;
                    }
                }
                Ok(())
            }
            MAP => {
                let n = self.varint()?;
                let n = self.count(n, "map")?;
                if n == 0 {
                    return Ok(());
                }
                let kinds = self.byte()?;
                for _ in 0..n {
                    for ty in [kinds >> 4, kinds & 0x0f] {
                        if matches!(ty, BOOL_TRUE | BOOL_FALSE) {
                            self.skip(1, "bool")?;
                        } else {
                            self.value(ty, depth + 1)?;
                        }
                    }
                }
                Ok(())
            }
            STRUCT => loop {
                let head = self.byte()?;
                let ty = head & 0x0f;
                if ty == 0 {
                    return Ok(());
                }
                if head >> 4 == 0 {
                    // a long-form field id (zigzag i16) follows
                    self.varint()?;
                }
                self.value(ty, depth + 1)?;
            },
            other => Err(format!(
                "the footer's Thrift has an unknown type {other} at byte {}",
                self.at.saturating_sub(1)
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_struct_with_every_kind_of_field_passes() {
        // field 1 i32 = 3, field 2 string "ab", field 3 list<i32> [1, 2], field 4 bool true,
        // field 5 struct { field 1 i64 = 1 }, field 6 map<string, i32> {"k": 1}, stop
        let bytes = [
            0x15, 0x06, // i32 zigzag(3)
            0x18, 0x02, b'a', b'b', // binary
            0x19, 0x25, 0x02, 0x04, // list of 2 i32
            0x11, // bool true
            0x1c, 0x16, 0x02, 0x00, // struct { i64 }
            0x1b, 0x01, 0x85, 0x01, b'k', 0x02, // map<binary, i32> of 1
            0x00,
        ];
        assert_eq!(check(&bytes), Ok(()));
    }

    #[test]
    fn a_list_longer_than_the_bytes_left_is_refused() {
        // field 1: a list of i32 declaring 2^31 elements (long form), then nothing
        let bytes = [0x19, 0xf5, 0x80, 0x80, 0x80, 0x80, 0x08, 0x00];
        let err = check(&bytes).unwrap_err();
        assert!(err.contains("list of 2147483648 elements"), "{err}");
    }

    #[test]
    fn a_string_longer_than_the_bytes_left_is_refused() {
        let bytes = [0x18, 0x7f, b'x', 0x00];
        assert!(check(&bytes).unwrap_err().contains("string of 127 bytes"));
    }

    #[test]
    fn truncated_and_unknown_input_is_refused() {
        assert!(check(&[]).unwrap_err().contains("ends early"));
        assert!(check(&[0x15]).unwrap_err().contains("ends early"));
        assert!(
            check(&[0x1e, 0x00])
                .unwrap_err()
                .contains("unknown type 14")
        );
        // a struct nested 100 deep
        let mut deep = vec![0x1c; 100];
        deep.extend(vec![0x00; 101]);
        assert!(check(&deep).unwrap_err().contains("nests deeper"));
    }
}
