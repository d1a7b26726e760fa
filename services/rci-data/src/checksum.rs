//! Checksums of a dataset file's bytes, so that a flipped bit is an error, not silent data.
//!
//! arrow-rs writes no Parquet page CRCs (its `PageHeader.crc` is always unset). It does verify
//! them on read, with its `crc` feature, which is on here: a file from a writer that sets them
//! (pyarrow's `page_checksum_enabled`) is checked page by page. For the files this crate
//! writes, the writer hashes every byte on its way to the file and records in the footer key
//! `rci.checksums` the XXH3-64 of each row group's bytes (the first range also covers the
//! leading `PAR1`); [`verify`] checks them before anything is decoded. What no range covers
//! is what the writer puts down when it closes the file: the page indexes (not read here)
//! and the footer, whose Thrift and JSON are parsed and checked against the data. The
//! check applies to files whose `created_by` says rci-data wrote them: a rewrite by another
//! tool keeps the key-value metadata but not the bytes, and is read unchecked.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use xxhash_rust::xxh3::Xxh3;

use crate::error::DataError;
use crate::posfile::read_exact_at;

/// Parquet key-value metadata key holding the JSON of [`Checksums`].
pub const CHECKSUMS_KEY: &str = "rci.checksums";

/// The `created_by` prefix of the files whose checksums are checked: those rci-data wrote.
pub(crate) const WRITER: &str = concat!(env!("CARGO_PKG_NAME"), " ");

/// The only algorithm written and read.
pub const ALGORITHM: &str = "xxh3-64";

/// The checksums of a file: contiguous byte ranges from offset 0 to the end of the last row
/// group, one per row group (the page indexes after it are written with the footer).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Checksums {
    pub algorithm: String,
    pub ranges: Vec<ByteRange>,
}

/// One range of the file and the XXH3-64 of its bytes, as 16 hex digits.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ByteRange {
    pub start: u64,
    pub len: u64,
    pub xxh3: String,
}

/// A writer that hashes and counts every byte it passes on; [`Self::cut`] closes the current
/// range.
pub(crate) struct Hashing<W> {
    inner: W,
    pos: u64,
    mark: u64,
    hasher: Xxh3,
}

impl<W: Write> Hashing<W> {
    pub(crate) fn new(inner: W) -> Self {
        Self {
            inner,
            pos: 0,
            mark: 0,
            hasher: Xxh3::new(),
        }
    }

    /// The range since the last cut (all bytes passed on so far; the caller flushes the
    /// buffers above first).
    pub(crate) fn cut(&mut self) -> ByteRange {
        let range = ByteRange {
            start: self.mark,
            len: self.pos - self.mark,
            xxh3: format!("{:016x}", self.hasher.digest()),
        };
        self.hasher.reset();
        self.mark = self.pos;
        range
    }

    pub(crate) fn position(&self) -> u64 {
        self.pos
    }

    pub(crate) fn into_inner(self) -> W {
        self.inner
    }
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.pos += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Check `file`'s bytes against the checksums its footer holds (`json`, the value of
/// [`CHECKSUMS_KEY`]); `data_end` is where the footer says its last row group ends.
pub(crate) fn verify(path: &Path, file: &File, json: &str, data_end: u64) -> Result<(), DataError> {
    let bad = |reason: String| DataError::BadMetadata {
        path: path.to_path_buf(),
        key: CHECKSUMS_KEY,
        reason,
    };
    let sums: Checksums = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
    if sums.algorithm != ALGORITHM {
        return Err(bad(format!(
            "algorithm `{}` (this build reads `{ALGORITHM}`)",
            sums.algorithm
        )));
    }
    let mut next = 0u64;
    for r in &sums.ranges {
        if r.start != next {
            return Err(bad(format!(
                "ranges are not contiguous: one starts at byte {} after one ending at {next}",
                r.start
            )));
        }
        next = r.start.saturating_add(r.len);
    }
    if next != data_end {
        return Err(DataError::Corrupt {
            path: path.to_path_buf(),
            reason: format!(
                "the checksummed bytes end at {next} but the row groups end at {data_end}"
            ),
        });
    }
    let mut buf = vec![0u8; 1 << 20];
    for (i, r) in sums.ranges.iter().enumerate() {
        let mut h = Xxh3::new();
        let (mut at, end) = (r.start, r.start + r.len);
        while at < end {
            let n = (end - at).min(buf.len() as u64) as usize;
            read_exact_at(file, &mut buf[..n], at).map_err(|e| DataError::io(path, e))?;
            h.update(&buf[..n]);
            at += n as u64;
        }
        let got = format!("{:016x}", h.digest());
        if got != r.xxh3 {
            return Err(DataError::Corrupt {
                path: path.to_path_buf(),
                reason: format!(
                    "bytes {}..{end} (row group {i}) fail their XXH3 checksum ({got}, the footer says {}): the file was changed after it was written",
                    r.start, r.xxh3
                ),
            });
        }
    }
    Ok(())
}
