//! A bounds-checked cursor over a byte buffer whose errors carry the byte offset.

use crate::error::ParseError;

pub(crate) struct Cursor<'a> {
    pub data: &'a [u8],
    pub pos: usize,
}

impl<'a> Cursor<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0 }
    }

    pub fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    pub fn take(&mut self, n: usize) -> Result<&'a [u8], ParseError> {
        if n > self.remaining() {
            return Err(ParseError::offset(
                self.pos,
                format!(
                    "unexpected end of file: {n} bytes needed, {} left (file is {} bytes)",
                    self.remaining(),
                    self.data.len()
                ),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn array<const N: usize>(&mut self) -> Result<[u8; N], ParseError> {
        Ok(self.take(N)?.try_into().expect("take returns N bytes"))
    }

    pub fn u8(&mut self) -> Result<u8, ParseError> {
        Ok(self.take(1)?[0])
    }
    pub fn u16_le(&mut self) -> Result<u16, ParseError> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    pub fn u32_le(&mut self) -> Result<u32, ParseError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    pub fn i32_le(&mut self) -> Result<i32, ParseError> {
        Ok(i32::from_le_bytes(self.array()?))
    }
    pub fn u64_le(&mut self) -> Result<u64, ParseError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    pub fn f64_be(&mut self) -> Result<f64, ParseError> {
        Ok(f64::from_be_bytes(self.array()?))
    }

    /// Bytes up to (not including) the next `\n`, which is consumed.
    pub fn line(&mut self) -> Result<&'a [u8], ParseError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| ParseError::offset(self.pos, "unexpected end of file: a line is not terminated"))?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }
}

/// Scalar types of binary formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    pub fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    /// Decodes one value from exactly `size()` bytes.
    pub fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! get {
            ($t:ty) => {{
                let a = b.try_into().expect("slice of the scalar's size");
                (if big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => get!(i16),
            Scalar::U16 => get!(u16),
            Scalar::I32 => get!(i32),
            Scalar::U32 => get!(u32),
            Scalar::I64 => get!(i64),
            Scalar::U64 => get!(u64),
            Scalar::F32 => get!(f32),
            Scalar::F64 => get!(f64),
        }
    }
}

/// Parses one text token as a number, naming the line and column on failure.
pub(crate) fn number(tok: &str, line: usize, what: &str) -> Result<f64, ParseError> {
    number_as(tok, line, what)
}

/// [`number`] straight to f32: rounding once (not through f64) reads a written f32 back exactly.
pub(crate) fn number_f32(tok: &str, line: usize, what: &str) -> Result<f32, ParseError> {
    number_as(tok, line, what)
}

fn number_as<T: std::str::FromStr>(tok: &str, line: usize, what: &str) -> Result<T, ParseError> {
    tok.parse::<T>()
        .map_err(|_| ParseError::line(line, format!("{what}: `{tok}` is not a number")))
}

/// Parses one text token as a non-negative integer.
pub(crate) fn count(tok: &str, line: usize, what: &str) -> Result<usize, ParseError> {
    tok.parse::<usize>()
        .map_err(|_| ParseError::line(line, format!("{what}: `{tok}` is not a non-negative integer")))
}

/// The buffer as UTF-8 text, or an error at the first invalid byte.
pub(crate) fn utf8(bytes: &[u8]) -> Result<&str, ParseError> {
    std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count();
        ParseError::line(line, "not valid UTF-8 text (is this a binary file? try --format)")
    })
}

/// Upper bound for a pre-allocation driven by a header count.
pub(crate) fn capacity(claimed: usize, bytes_left: usize, min_item: usize) -> usize {
    claimed.min(bytes_left / min_item.max(1))
}
