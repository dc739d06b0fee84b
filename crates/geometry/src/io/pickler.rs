//! Writes Python pickles (protocol 3) of [`Value`]s, numpy arrays included in the form numpy
//! itself emits (`_reconstruct` plus a `BUILD` state), and legacy `torch.save` streams. Lets
//! users and tests produce the 3DMatch release's pair lists and fragments without Python.

use super::npy::Dtype;
use super::pickle::Value;

fn global(out: &mut Vec<u8>, module: &str, name: &str) {
    out.push(b'c');
    out.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
}

fn int(out: &mut Vec<u8>, v: i64) {
    if let Ok(small) = i32::try_from(v) {
        out.push(b'J');
        out.extend_from_slice(&small.to_le_bytes());
    } else {
        out.extend_from_slice(&[0x8a, 8]);
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn text(out: &mut Vec<u8>, s: &str) {
    out.push(b'X');
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn bytes(out: &mut Vec<u8>, b: &[u8]) {
    out.push(b'B');
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b);
}

fn value(out: &mut Vec<u8>, v: &Value) {
    match v {
        Value::None => out.push(b'N'),
        Value::Bool(b) => out.push(if *b { 0x88 } else { 0x89 }),
        Value::Int(i) => int(out, *i),
        Value::BigInt(b) => {
            out.extend_from_slice(&[0x8a, b.len() as u8]);
            out.extend_from_slice(b);
        }
        Value::Float(f) => {
            out.push(b'G');
            out.extend_from_slice(&f.to_be_bytes());
        }
        Value::Str(s) => text(out, s),
        Value::Bytes(b) => bytes(out, b),
        Value::List(items) | Value::Set(items) => {
            out.extend_from_slice(b"](");
            items.iter().for_each(|x| value(out, x));
            out.push(b'e');
        }
        Value::Tuple(items) => {
            out.push(b'(');
            items.iter().for_each(|x| value(out, x));
            out.push(b't');
        }
        Value::Dict(items) => {
            out.extend_from_slice(b"}(");
            for (k, x) in items {
                value(out, k);
                value(out, x);
            }
            out.push(b'u');
        }
        Value::Global { module, name } => global(out, module, name),
        Value::Object { class, args, state } => {
            value(out, class);
            value(out, args);
            out.push(b'R');
            if let Some(s) = state {
                value(out, s);
                out.push(b'b');
            }
        }
        Value::Array(a) => array(out, &a.shape, &a.data, Dtype::F64),
    }
}

/// `numpy.core.multiarray._reconstruct(ndarray, (0,), b'b')` then the state
/// `(1, shape, dtype, False, raw little-endian bytes)`.
fn array(out: &mut Vec<u8>, shape: &[usize], data: &[f64], dtype: Dtype) {
    global(out, "numpy.core.multiarray", "_reconstruct");
    global(out, "numpy", "ndarray");
    out.extend_from_slice(&[b'K', 0, 0x85, b'C', 1, b'b', 0x87, b'R']);
    out.extend_from_slice(&[b'(', b'K', 1, b'(']);
    shape.iter().for_each(|&d| int(out, d as i64));
    out.push(b't');
    global(out, "numpy", "dtype");
    text(out, if dtype == Dtype::F64 { "f8" } else { "f4" });
    out.extend_from_slice(&[b'K', 0, b'K', 1, 0x87, b'R', b'(', b'K', 3]);
    text(out, "<");
    out.extend_from_slice(b"NNN");
    int(out, -1);
    int(out, -1);
    out.extend_from_slice(&[b'K', 0, b't', b'b', 0x89]);
    let raw: Vec<u8> = match dtype {
        Dtype::F64 => data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        Dtype::F32 => data.iter().flat_map(|&v| (v as f32).to_le_bytes()).collect(),
    };
    bytes(out, &raw);
    out.extend_from_slice(b"tb");
}

/// One pickle of `v` (numpy arrays as float64).
pub fn to_bytes(v: &Value) -> Vec<u8> {
    let mut out = vec![0x80, 3];
    value(&mut out, v);
    out.push(b'.');
    out
}

/// A legacy `torch.save` stream of `v` (what the 3DMatch release's `.pth` fragments are).
pub fn torch_legacy(v: &Value) -> Vec<u8> {
    let s = |x: &str| Value::Str(x.into());
    let info = Value::Dict(vec![
        (s("protocol_version"), Value::Int(1001)),
        (s("little_endian"), Value::Bool(true)),
        (
            s("type_sizes"),
            Value::Dict(vec![
                (s("short"), Value::Int(2)),
                (s("int"), Value::Int(4)),
                (s("long"), Value::Int(4)),
            ]),
        ),
    ]);
    let magic = Value::BigInt(vec![0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19]);
    [magic, Value::Int(1001), info, v.clone(), Value::List(vec![])]
        .iter()
        .flat_map(to_bytes)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::npy::Array;
    use super::super::{pickle, torch};
    use super::*;

    #[test]
    fn pickles_and_torch_streams_read_back() {
        let a = Array {
            shape: vec![2, 3],
            data: vec![1.0, 2.0, 3.0, -4.0, 5.5, 6.0],
        };
        let v = Value::Dict(vec![
            (
                Value::Str("src".into()),
                Value::List(vec![Value::Str("a/b.pth".into())]),
            ),
            (Value::Str("rot".into()), Value::List(vec![Value::Array(a.clone())])),
            (
                Value::Str("n".into()),
                Value::Tuple(vec![Value::Int(-7), Value::Int(1 << 40), Value::None]),
            ),
            (Value::Str("x".into()), Value::Float(0.25)),
        ]);
        assert_eq!(pickle::parse(&to_bytes(&v)).unwrap(), v);
        let cloud = torch::parse_cloud(&torch_legacy(&Value::Array(a))).unwrap();
        assert_eq!(cloud.points, vec![[1.0, 2.0, 3.0], [-4.0, 5.5, 6.0]]);
    }
}
