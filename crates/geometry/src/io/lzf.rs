//! LZF decompression (the codec of PCD `binary_compressed`).

use crate::error::ParseError;

/// Decompresses `input` into exactly `expected` bytes; offsets in errors are relative to
/// `base` (the position of the compressed block in its file).
pub fn decompress(input: &[u8], expected: usize, base: usize) -> Result<Vec<u8>, ParseError> {
    let mut out = Vec::with_capacity(expected);
    let mut ip = 0;
    let err = |at: usize, msg: &str| ParseError::offset(base + at, format!("corrupt LZF data: {msg}"));
    while ip < input.len() {
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            if ip + len > input.len() {
                return Err(err(ip, "literal run past the end of the block"));
            }
            if out.len() + len > expected {
                return Err(err(ip, "output larger than the declared size"));
            }
            out.extend_from_slice(&input[ip..ip + len]);
            ip += len;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *input.get(ip).ok_or_else(|| err(ip, "truncated back-reference"))? as usize;
                ip += 1;
            }
            len += 2;
            let lo = *input.get(ip).ok_or_else(|| err(ip, "truncated back-reference"))? as usize;
            ip += 1;
            let dist = ((ctrl & 0x1f) << 8) + lo + 1;
            if dist > out.len() {
                return Err(err(ip, "back-reference before the start of the output"));
            }
            if out.len() + len > expected {
                return Err(err(ip, "output larger than the declared size"));
            }
            let start = out.len() - dist;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != expected {
        return Err(ParseError::offset(
            base + input.len(),
            format!("LZF block decompresses to {} bytes, header says {expected}", out.len()),
        ));
    }
    Ok(out)
}

/// A valid LZF stream of literal runs only (used to write test files).
pub fn literal_stream(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + data.len() / 32 + 1);
    for chunk in data.chunks(32) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literals_and_back_references() {
        // "abc" literal, then a back-reference of length 7 (ctrl len 5 -> 5 + 2) at distance 3.
        let stream = [2, b'a', b'b', b'c', (5 << 5), 2];
        assert_eq!(decompress(&stream, 10, 0).unwrap(), b"abcabcabca");
        // Long form: len field 7 + extra 3 -> 12 bytes, distance 1.
        let stream = [0, b'z', (7 << 5), 3, 0];
        assert_eq!(decompress(&stream, 13, 0).unwrap(), vec![b'z'; 13]);
        let data: Vec<u8> = (0..100u8).collect();
        assert_eq!(decompress(&literal_stream(&data), 100, 0).unwrap(), data);
    }

    #[test]
    fn corrupt_streams_are_errors() {
        assert!(decompress(&[5, 1, 2], 6, 0).is_err());
        assert!(decompress(&[(1 << 5), 9], 3, 0).is_err());
        assert!(decompress(&[0, 1], 5, 0).is_err());
        assert!(decompress(&[3, 1, 2, 3, 4], 2, 0).is_err());
    }
}
