//! The small JSON reader and writer of the exec protocol.
//!
//! Written here rather than taken from a library for two properties the
//! protocol needs: numbers are read with Rust's correctly rounded
//! `str::parse::<f64>` and written with its shortest round-trip form
//! (`{:?}`), so a float crosses the pipe bit for bit (Python's `repr` and
//! `json` write and read the same shortest forms); and the reader accepts
//! the literals `NaN`, `Infinity` and `-Infinity` that Python's `json`
//! writes for non-finite numbers, so that a program returning NaN is told
//! apart from one printing garbage. Integers without a fraction or exponent
//! also keep their exact `u64` value.
//!
//! Nesting is limited to [`MAX_DEPTH`] levels; an object with a key twice is
//! refused.

use std::fmt::Write as _;

/// Deepest nesting of arrays and objects a line may have.
pub const MAX_DEPTH: usize = 8;

/// A JSON value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// `null`.
    Null,
    /// `true` or `false`.
    Bool(bool),
    /// A number; `int` holds its exact value when it was written as a
    /// non-negative integer that fits a `u64`.
    Num {
        /// The value, correctly rounded.
        value: f64,
        /// The exact integer, if it was one.
        int: Option<u64>,
    },
    /// A string.
    Str(String),
    /// An array.
    Arr(Vec<Value>),
    /// An object, its members in the order written.
    Obj(Vec<(String, Value)>),
}

/// Parses one JSON text (surrounding white space allowed).
///
/// # Errors
/// A message saying what is wrong and at which byte.
pub fn parse(text: &str) -> Result<Value, String> {
    let mut p = Parser { s: text.as_bytes(), i: 0 };
    p.ws();
    let v = p.value(0)?;
    p.ws();
    if p.i != p.s.len() {
        return Err(p.err("text after the value"));
    }
    Ok(v)
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn err(&self, what: &str) -> String {
        format!("{what} at byte {}", self.i)
    }

    fn ws(&mut self) {
        while self.i < self.s.len() && matches!(self.s[self.i], b' ' | b'\t' | b'\n' | b'\r') {
            self.i += 1;
        }
    }

    fn eat(&mut self, lit: &str) -> bool {
        if self.s[self.i..].starts_with(lit.as_bytes()) {
            self.i += lit.len();
            true
        } else {
            false
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value, String> {
        let Some(&c) = self.s.get(self.i) else { return Err(self.err("unexpected end")) };
        match c {
            b'{' | b'[' if depth >= MAX_DEPTH => Err(self.err("nesting too deep")),
            b'{' => self.object(depth + 1),
            b'[' => self.array(depth + 1),
            b'"' => self.string().map(Value::Str),
            b't' if self.eat("true") => Ok(Value::Bool(true)),
            b'f' if self.eat("false") => Ok(Value::Bool(false)),
            b'n' if self.eat("null") => Ok(Value::Null),
            b'N' if self.eat("NaN") => Ok(Value::Num { value: f64::NAN, int: None }),
            b'I' if self.eat("Infinity") => Ok(Value::Num { value: f64::INFINITY, int: None }),
            b'-' if self.eat("-Infinity") => Ok(Value::Num { value: f64::NEG_INFINITY, int: None }),
            b'-' | b'0'..=b'9' => self.number(),
            _ => Err(self.err("expected a value")),
        }
    }

    fn object(&mut self, depth: usize) -> Result<Value, String> {
        self.i += 1;
        let mut members: Vec<(String, Value)> = Vec::new();
        self.ws();
        if self.eat("}") {
            return Ok(Value::Obj(members));
        }
        loop {
            self.ws();
            if self.s.get(self.i) != Some(&b'"') {
                return Err(self.err("expected a key"));
            }
            let key = self.string()?;
            if members.iter().any(|(k, _)| *k == key) {
                return Err(self.err(&format!("key \"{key}\" given twice")));
            }
            self.ws();
            if !self.eat(":") {
                return Err(self.err("expected ':'"));
            }
            self.ws();
            let v = self.value(depth)?;
            members.push((key, v));
            self.ws();
            if self.eat(",") {
                continue;
            }
            if self.eat("}") {
                return Ok(Value::Obj(members));
            }
            return Err(self.err("expected ',' or '}'"));
        }
    }

    fn array(&mut self, depth: usize) -> Result<Value, String> {
        self.i += 1;
        let mut items = Vec::new();
        self.ws();
        if self.eat("]") {
            return Ok(Value::Arr(items));
        }
        loop {
            self.ws();
            items.push(self.value(depth)?);
            self.ws();
            if self.eat(",") {
                continue;
            }
            if self.eat("]") {
                return Ok(Value::Arr(items));
            }
            return Err(self.err("expected ',' or ']'"));
        }
    }

    fn number(&mut self) -> Result<Value, String> {
        let start = self.i;
        let digits = |p: &mut Self| {
            let from = p.i;
            while p.i < p.s.len() && p.s[p.i].is_ascii_digit() {
                p.i += 1;
            }
            p.i - from
        };
        let negative = self.eat("-");
        let int_start = self.i;
        let n = digits(self);
        if n == 0 || (n > 1 && self.s[int_start] == b'0') {
            return Err(self.err("malformed number"));
        }
        let mut integer = true;
        if self.eat(".") {
            integer = false;
            if digits(self) == 0 {
                return Err(self.err("malformed number"));
            }
        }
        if self.i < self.s.len() && matches!(self.s[self.i], b'e' | b'E') {
            integer = false;
            self.i += 1;
            if self.i < self.s.len() && matches!(self.s[self.i], b'+' | b'-') {
                self.i += 1;
            }
            if digits(self) == 0 {
                return Err(self.err("malformed number"));
            }
        }
        // ASCII by construction.
        let text = std::str::from_utf8(&self.s[start..self.i]).map_err(|_| self.err("malformed number"))?;
        let value: f64 = text.parse().map_err(|_| self.err("malformed number"))?;
        let int = if integer && !negative { text.parse::<u64>().ok() } else { None };
        Ok(Value::Num { value, int })
    }

    fn string(&mut self) -> Result<String, String> {
        self.i += 1;
        let mut out = String::new();
        loop {
            let start = self.i;
            while self.i < self.s.len() && !matches!(self.s[self.i], b'"' | b'\\') && self.s[self.i] >= 0x20 {
                self.i += 1;
            }
            out.push_str(std::str::from_utf8(&self.s[start..self.i]).map_err(|_| self.err("invalid UTF-8"))?);
            match self.s.get(self.i) {
                Some(b'"') => {
                    self.i += 1;
                    return Ok(out);
                }
                Some(b'\\') => {
                    self.i += 1;
                    let Some(&e) = self.s.get(self.i) else { return Err(self.err("unexpected end")) };
                    self.i += 1;
                    match e {
                        b'"' => out.push('"'),
                        b'\\' => out.push('\\'),
                        b'/' => out.push('/'),
                        b'b' => out.push('\u{8}'),
                        b'f' => out.push('\u{c}'),
                        b'n' => out.push('\n'),
                        b'r' => out.push('\r'),
                        b't' => out.push('\t'),
                        b'u' => {
                            let hi = self.hex4()?;
                            let code = if (0xD800..0xDC00).contains(&hi) {
                                if !self.eat("\\u") {
                                    return Err(self.err("lone surrogate"));
                                }
                                let lo = self.hex4()?;
                                if !(0xDC00..0xE000).contains(&lo) {
                                    return Err(self.err("lone surrogate"));
                                }
                                0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00)
                            } else {
                                hi
                            };
                            out.push(char::from_u32(code).ok_or_else(|| self.err("invalid escape"))?);
                        }
                        _ => return Err(self.err("invalid escape")),
                    }
                }
                Some(_) => return Err(self.err("control character in a string")),
                None => return Err(self.err("unterminated string")),
            }
        }
    }

    fn hex4(&mut self) -> Result<u32, String> {
        let h = self.s.get(self.i..self.i + 4).ok_or_else(|| self.err("short \\u escape"))?;
        let h = std::str::from_utf8(h).map_err(|_| self.err("invalid escape"))?;
        let v = u32::from_str_radix(h, 16).map_err(|_| self.err("invalid escape"))?;
        self.i += 4;
        Ok(v)
    }
}

/// Appends `x` in its shortest form that reads back to the same bits
/// (`-0.0`, `5e-324` and `1e308` included). Non-finite numbers are written
/// as Python writes them (`NaN`, `Infinity`, `-Infinity`); the worker never
/// sends one.
pub fn write_f64(out: &mut String, x: f64) {
    if x.is_nan() {
        out.push_str("NaN");
    } else if x.is_infinite() {
        out.push_str(if x > 0.0 { "Infinity" } else { "-Infinity" });
    } else {
        let _ = write!(out, "{x:?}");
    }
}

/// Appends `[x0,x1,…]`.
pub fn write_f64s(out: &mut String, xs: &[f64]) {
    out.push('[');
    for (i, &x) in xs.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        write_f64(out, x);
    }
    out.push(']');
}

/// Appends `s` as a JSON string.
pub fn write_str(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(x: f64) -> f64 {
        let mut s = String::new();
        write_f64(&mut s, x);
        match parse(&s).unwrap() {
            Value::Num { value, .. } => value,
            other => panic!("{s}: {other:?}"),
        }
    }

    #[test]
    fn floats_round_trip_bit_for_bit() {
        let tricky = [
            0.0,
            -0.0,
            0.1,
            1.0 / 3.0,
            1e308,
            -1e308,
            f64::MAX,
            f64::MIN_POSITIVE,
            5e-324,
            -5e-324,
            f64::from_bits(0x000F_FFFF_FFFF_FFFF), // the largest subnormal
            9007199254740993.0,
            123456789012345680.0,
            std::f64::consts::PI,
            1e-7,
            1e21,
            1e22,
            0.30000000000000004,
        ];
        for x in tricky {
            assert_eq!(round_trip(x).to_bits(), x.to_bits(), "{x:?}");
        }
        // A deterministic sweep over bit patterns, subnormals included.
        let mut bits = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..20_000 {
            bits ^= bits << 13;
            bits ^= bits >> 7;
            bits ^= bits << 17;
            let x = f64::from_bits(bits);
            if x.is_finite() {
                assert_eq!(round_trip(x).to_bits(), bits, "{x:?}");
            }
            let sub = f64::from_bits(bits & 0x800F_FFFF_FFFF_FFFF);
            assert_eq!(round_trip(sub).to_bits(), sub.to_bits(), "{sub:?}");
        }
    }

    #[test]
    fn python_s_forms_read_back_exactly() {
        // What Python's repr writes for these numbers.
        for (text, x) in [
            ("1e+308", 1e308),
            ("5e-324", 5e-324),
            ("-0.0", -0.0),
            ("1.7976931348623157e+308", f64::MAX),
            ("2.2250738585072014e-308", f64::MIN_POSITIVE),
            ("0.1", 0.1),
        ] {
            let Value::Num { value, .. } = parse(text).unwrap() else { panic!("{text}") };
            assert_eq!(value.to_bits(), x.to_bits(), "{text}");
        }
        assert!(matches!(parse("NaN").unwrap(), Value::Num { value, .. } if value.is_nan()));
        assert_eq!(parse("-Infinity").unwrap(), Value::Num { value: f64::NEG_INFINITY, int: None });
    }

    #[test]
    fn integers_keep_their_exact_value() {
        assert_eq!(
            parse("18446744073709551615").unwrap(),
            Value::Num { value: 1.8446744073709552e19, int: Some(u64::MAX) }
        );
        assert_eq!(parse("3").unwrap(), Value::Num { value: 3.0, int: Some(3) });
        assert!(matches!(parse("3.0").unwrap(), Value::Num { int: None, .. }));
        assert!(matches!(parse("-3").unwrap(), Value::Num { int: None, .. }));
    }

    #[test]
    fn strings_escape_and_unescape() {
        let s = "a\"b\\c\nd\u{1}é😀";
        let mut out = String::new();
        write_str(&mut out, s);
        assert_eq!(parse(&out).unwrap(), Value::Str(s.into()));
        assert_eq!(parse(r#""\ud83d\ude00""#).unwrap(), Value::Str("😀".into()));
    }

    #[test]
    fn malformed_text_is_an_error_naming_the_place() {
        for bad in [
            "",
            "{",
            "[1,]",
            "{\"a\":1,}",
            "01",
            "1.",
            "1e",
            "-",
            "nul",
            "\"abc",
            "{\"a\" 1}",
            "[1] x",
            "{\"a\":1,\"a\":2}",
            "\"\\x\"",
            "\"\\ud800\"",
            "\"a\u{1}\"",
            "[[[[[[[[[1]]]]]]]]]",
            "+1",
            ".5",
        ] {
            let e = parse(bad).unwrap_err();
            assert!(e.contains("at byte"), "{bad}: {e}");
        }
        assert!(parse(" {\"a\": [1, 2.5, null, true, false, \"x\"]} ").is_ok());
    }
}
