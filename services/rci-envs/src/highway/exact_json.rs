//! A small JSON reader whose numbers are parsed exactly (std `str::parse::<f64>`, correctly
//! rounded), producing a `serde_json::Value`.
//!
//! serde_json without its `float_roundtrip` feature parses some 17-digit floats 1 ULP off,
//! which would break the bit-exact scene round trip (dump -> JSON -> load). `from_value` on
//! the resulting `Value` then reads every f64 back unchanged.

use serde_json::{Map, Number, Value};

/// Parse `text` into a `Value` with exactly rounded numbers.
pub fn parse(text: &str) -> Result<Value, serde_json::Error> {
    let mut p = Parser { s: text.as_bytes(), i: 0 };
    p.ws();
    let v = p.value(0)?;
    p.ws();
    if p.i != p.s.len() {
        return Err(p.err("trailing characters"));
    }
    Ok(v)
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

const MAX_DEPTH: usize = 128;

impl Parser<'_> {
    fn err(&self, msg: &str) -> serde_json::Error {
        <serde_json::Error as serde::de::Error>::custom(format!("{msg} at byte {}", self.i))
    }

    fn ws(&mut self) {
        while self.i < self.s.len() && matches!(self.s[self.i], b' ' | b'\t' | b'\n' | b'\r') {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        if self.s.get(self.i) == Some(&c) {
            self.i += 1;
            true
        } else {
            false
        }
    }

    fn lit(&mut self, word: &str, v: Value) -> Result<Value, serde_json::Error> {
        if self.s[self.i..].starts_with(word.as_bytes()) {
            self.i += word.len();
            Ok(v)
        } else {
            Err(self.err("invalid literal"))
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value, serde_json::Error> {
        if depth > MAX_DEPTH {
            return Err(self.err("nesting too deep"));
        }
        match self.s.get(self.i) {
            None => Err(self.err("unexpected end of input")),
            Some(b'{') => {
                self.i += 1;
                let mut m = Map::new();
                self.ws();
                if self.eat(b'}') {
                    return Ok(Value::Object(m));
                }
                loop {
                    self.ws();
                    let k = self.string()?;
                    self.ws();
                    if !self.eat(b':') {
                        return Err(self.err("expected ':'"));
                    }
                    self.ws();
                    let v = self.value(depth + 1)?;
                    m.insert(k, v);
                    self.ws();
                    if self.eat(b',') {
                        continue;
                    }
                    if self.eat(b'}') {
                        return Ok(Value::Object(m));
                    }
                    return Err(self.err("expected ',' or '}'"));
                }
            }
            Some(b'[') => {
                self.i += 1;
                let mut a = Vec::new();
                self.ws();
                if self.eat(b']') {
                    return Ok(Value::Array(a));
                }
                loop {
                    self.ws();
                    a.push(self.value(depth + 1)?);
                    self.ws();
                    if self.eat(b',') {
                        continue;
                    }
                    if self.eat(b']') {
                        return Ok(Value::Array(a));
                    }
                    return Err(self.err("expected ',' or ']'"));
                }
            }
            Some(b'"') => Ok(Value::String(self.string()?)),
            Some(b't') => self.lit("true", Value::Bool(true)),
            Some(b'f') => self.lit("false", Value::Bool(false)),
            Some(b'n') => self.lit("null", Value::Null),
            Some(_) => self.number(),
        }
    }

    fn string(&mut self) -> Result<String, serde_json::Error> {
        if !self.eat(b'"') {
            return Err(self.err("expected a string"));
        }
        let start = self.i;
        // Fast path: no escapes.
        while self.i < self.s.len() && self.s[self.i] != b'"' && self.s[self.i] != b'\\' {
            self.i += 1;
        }
        if self.eat(b'"') {
            return std::str::from_utf8(&self.s[start..self.i - 1])
                .map(str::to_owned)
                .map_err(|_| self.err("invalid UTF-8"));
        }
        // Escapes: hand the literal to serde_json.
        self.i = start;
        let mut esc = false;
        while self.i < self.s.len() {
            let c = self.s[self.i];
            self.i += 1;
            if esc {
                esc = false;
            } else if c == b'\\' {
                esc = true;
            } else if c == b'"' {
                let lit = std::str::from_utf8(&self.s[start - 1..self.i]).map_err(|_| self.err("invalid UTF-8"))?;
                return serde_json::from_str(lit);
            }
        }
        Err(self.err("unterminated string"))
    }

    fn number(&mut self) -> Result<Value, serde_json::Error> {
        let start = self.i;
        let mut float = false;
        while self.i < self.s.len() {
            match self.s[self.i] {
                b'0'..=b'9' | b'-' | b'+' => {}
                b'.' | b'e' | b'E' => float = true,
                _ => break,
            }
            self.i += 1;
        }
        let tok = std::str::from_utf8(&self.s[start..self.i]).map_err(|_| self.err("invalid number"))?;
        let valid = {
            let t = tok.strip_prefix('-').unwrap_or(tok);
            t.starts_with(|c: char| c.is_ascii_digit()) && !t.ends_with(['.', 'e', 'E', '+', '-'])
        };
        if tok.is_empty() || !valid {
            return Err(self.err("invalid number"));
        }
        if !float {
            if let Ok(u) = tok.parse::<u64>() {
                return Ok(Value::Number(u.into()));
            }
            if let Ok(i) = tok.parse::<i64>() {
                return Ok(Value::Number(i.into()));
            }
        }
        let f: f64 = tok.parse().map_err(|_| self.err("invalid number"))?;
        Number::from_f64(f).map(Value::Number).ok_or_else(|| self.err("number out of range"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_are_exact() {
        let xs = [225.81642451962202f64, 0.1, 1e-300, 6.747949163881918, -3.27758288099732, 5e-324];
        for x in xs {
            let s = serde_json::to_string(&x).unwrap();
            let v = parse(&s).unwrap();
            assert_eq!(v.as_f64().unwrap().to_bits(), x.to_bits(), "{s}");
        }
        let v = parse(r#" {"a": [1, -2, 3.5e2, true, null, "x\"y"], "b": {}} "#).unwrap();
        assert_eq!(v["a"][2].as_f64(), Some(350.0));
        assert_eq!(v["a"][5].as_str(), Some("x\"y"));
        for bad in ["{", "[1,]", "1e999", "-", "01x", "{\"a\" 1}", "tru", "[1] 2"] {
            assert!(parse(bad).is_err(), "{bad}");
        }
    }
}
