//! A small Python pickle reader (protocols 0-5, no code execution): enough for the dicts,
//! lists, tuples, numbers, strings and numpy arrays / scalars of the 3DMatch metadata and
//! fragment files. Globals are never imported: numpy's reconstructors and `_codecs.encode`
//! are recognised by name; any other class becomes an inert [`Value::Object`].

use std::collections::HashMap;

use super::bytes::Cursor;
use super::npy::{self, Dtype};
use crate::error::ParseError;

/// A decoded pickle value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit in i64 (little-endian two's complement bytes).
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Value>),
    Tuple(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Set(Vec<Value>),
    Global {
        module: String,
        name: String,
    },
    /// An instance of a class this reader does not model.
    Object {
        class: Box<Value>,
        args: Box<Value>,
        state: Option<Box<Value>>,
    },
    Array(npy::Array),
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(f) => Some(*f),
            Value::Int(i) => Some(*i as f64),
            Value::Bool(b) => Some(*b as u8 as f64),
            Value::Array(a) if a.data.len() == 1 => Some(a.data[0]),
            _ => None,
        }
    }
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }
    /// Items of a list or tuple.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) | Value::Set(v) => Some(v),
            _ => None,
        }
    }
    /// Looks a string key up in a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v),
            _ => None,
        }
    }
    pub fn as_array(&self) -> Option<&npy::Array> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }
    /// A short description for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Set(_) => "set",
            Value::Global { .. } => "class",
            Value::Object { .. } => "object",
            Value::Array(_) => "numpy array",
        }
    }
}

/// Nodes of the object graph while unpickling. Containers refer to other nodes by id so that
/// memoised objects mutated later (e.g. a numpy dtype built after it was memoised) are seen
/// with their final state wherever they are referenced.
#[derive(Debug, Clone)]
enum Node {
    Leaf(Value),
    List(Vec<usize>),
    Tuple(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Set(Vec<usize>),
    Object {
        class: usize,
        args: usize,
        state: Option<usize>,
    },
    /// `numpy.dtype(descr, ...)`; the byte order arrives with BUILD.
    Dtype {
        descr: String,
        big: Option<bool>,
    },
    /// `ndarray` awaiting its BUILD state.
    PendingArray,
    /// A numpy scalar: dtype node and raw bytes node.
    Scalar {
        dtype: usize,
        data: usize,
    },
}

const MAX_DEPTH: usize = 512;

struct Machine<'a> {
    cur: Cursor<'a>,
    nodes: Vec<Node>,
    stack: Vec<usize>,
    marks: Vec<usize>,
    memo: HashMap<u64, usize>,
}

fn global_name(module: &str, name: &str) -> String {
    format!("{module}.{name}")
}

impl<'a> Machine<'a> {
    fn err(&self, at: usize, msg: impl Into<String>) -> ParseError {
        ParseError::offset(at, msg)
    }

    fn push(&mut self, node: Node) -> usize {
        self.nodes.push(node);
        let id = self.nodes.len() - 1;
        self.stack.push(id);
        id
    }

    fn pop(&mut self, at: usize) -> Result<usize, ParseError> {
        if self.marks.last().is_some_and(|&m| m >= self.stack.len()) {
            return Err(self.err(at, "stack underflow (popped past a MARK)"));
        }
        self.stack.pop().ok_or_else(|| self.err(at, "stack underflow"))
    }

    fn top(&self, at: usize) -> Result<usize, ParseError> {
        self.stack
            .last()
            .copied()
            .ok_or_else(|| self.err(at, "stack underflow"))
    }

    fn pop_mark(&mut self, at: usize) -> Result<Vec<usize>, ParseError> {
        let m = self.marks.pop().ok_or_else(|| self.err(at, "no MARK on the stack"))?;
        Ok(self.stack.split_off(m.min(self.stack.len())))
    }

    fn leaf(&self, id: usize) -> Option<&Value> {
        match &self.nodes[id] {
            Node::Leaf(v) => Some(v),
            _ => None,
        }
    }

    fn text_line(&mut self) -> Result<&'a str, ParseError> {
        let at = self.cur.pos;
        let l = self.cur.line()?;
        std::str::from_utf8(l)
            .map(|s| s.trim_end_matches('\r'))
            .map_err(|_| self.err(at, "text argument is not UTF-8"))
    }

    fn sized(&mut self, n: u64) -> Result<&'a [u8], ParseError> {
        let n = usize::try_from(n).map_err(|_| self.err(self.cur.pos, "length too large"))?;
        self.cur.take(n)
    }

    fn utf8(&self, b: &[u8], at: usize) -> Result<String, ParseError> {
        String::from_utf8(b.to_vec()).map_err(|_| self.err(at, "string is not UTF-8"))
    }

    fn memo_put(&mut self, key: u64, at: usize) -> Result<(), ParseError> {
        let id = self.top(at)?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn memo_get(&mut self, key: u64, at: usize) -> Result<(), ParseError> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.err(at, format!("memo key {key} was never stored")))?;
        self.stack.push(id);
        Ok(())
    }

    fn global(&mut self, module: String, name: String) {
        self.push(Node::Leaf(Value::Global { module, name }));
    }

    /// `callable(*args)` for the callables this reader understands.
    fn reduce(&mut self, callable: usize, args: usize, at: usize) -> Result<(), ParseError> {
        let name = match self.leaf(callable) {
            Some(Value::Global { module, name }) => global_name(module, name),
            _ => String::new(),
        };
        let arg_ids = match &self.nodes[args] {
            Node::Tuple(v) => v.clone(),
            _ => return Err(self.err(at, "REDUCE arguments are not a tuple")),
        };
        let node = match name.as_str() {
            "_codecs.encode" => {
                // Python 3 bytes pickled at protocol < 3: `_codecs.encode(text, 'latin1')`.
                let text = arg_ids.first().and_then(|&i| self.leaf(i)).and_then(Value::as_str);
                let text = text.ok_or_else(|| self.err(at, "_codecs.encode expects a string"))?;
                let bytes: Option<Vec<u8>> = text.chars().map(|c| u8::try_from(c as u32).ok()).collect();
                Node::Leaf(Value::Bytes(
                    bytes.ok_or_else(|| self.err(at, "_codecs.encode text is not latin-1"))?,
                ))
            }
            "numpy.core.multiarray._reconstruct" | "numpy._core.multiarray._reconstruct" => Node::PendingArray,
            "numpy.dtype" => {
                let descr = arg_ids.first().and_then(|&i| self.leaf(i)).and_then(Value::as_str);
                Node::Dtype {
                    descr: descr
                        .ok_or_else(|| self.err(at, "numpy.dtype expects a type string"))?
                        .to_string(),
                    big: None,
                }
            }
            "numpy.core.multiarray.scalar" | "numpy._core.multiarray.scalar" => match arg_ids.as_slice() {
                [d, b] => Node::Scalar { dtype: *d, data: *b },
                _ => return Err(self.err(at, "numpy scalar expects (dtype, bytes)")),
            },
            "collections.OrderedDict" => Node::Dict(Vec::new()),
            _ => Node::Object {
                class: callable,
                args,
                state: None,
            },
        };
        self.push(node);
        Ok(())
    }

    fn build(&mut self, target: usize, state: usize, at: usize) -> Result<(), ParseError> {
        match self.nodes[target].clone() {
            Node::Dtype { descr, .. } => {
                // State: (version, byteorder, ...).
                let order = match &self.nodes[state] {
                    Node::Tuple(items) => items
                        .get(1)
                        .and_then(|&i| self.leaf(i))
                        .and_then(Value::as_str)
                        .map(str::to_string),
                    _ => None,
                };
                self.nodes[target] = Node::Dtype {
                    descr,
                    big: Some(order.as_deref() == Some(">")),
                };
            }
            Node::PendingArray => {
                let array = self.array_from_state(state, at)?;
                self.nodes[target] = Node::Leaf(Value::Array(array));
            }
            Node::Object { class, args, .. } => {
                self.nodes[target] = Node::Object {
                    class,
                    args,
                    state: Some(state),
                };
            }
            _ => {} // BUILD on plain containers sets attributes we do not model.
        }
        Ok(())
    }

    fn dtype_of(&self, id: usize, at: usize) -> Result<(Dtype, bool), ParseError> {
        match &self.nodes[id] {
            Node::Dtype { descr, big } => {
                let (ty, b) = npy::parse_descr(descr).ok_or_else(|| {
                    self.err(
                        at,
                        format!("numpy dtype `{descr}` is not supported (float32 or float64 expected)"),
                    )
                })?;
                Ok((ty, big.unwrap_or(b)))
            }
            _ => Err(self.err(at, "expected a numpy dtype")),
        }
    }

    fn array_from_state(&self, state: usize, at: usize) -> Result<npy::Array, ParseError> {
        let Node::Tuple(items) = &self.nodes[state] else {
            return Err(self.err(at, "ndarray state is not a tuple"));
        };
        let [_, shape, dtype, fortran, data] = items.as_slice() else {
            return Err(self.err(at, "ndarray state is not (version, shape, dtype, fortran, data)"));
        };
        let shape: Vec<usize> = match &self.nodes[*shape] {
            Node::Tuple(dims) => dims
                .iter()
                .map(|&d| {
                    self.leaf(d)
                        .and_then(Value::as_i64)
                        .and_then(|v| usize::try_from(v).ok())
                })
                .collect::<Option<_>>()
                .ok_or_else(|| self.err(at, "ndarray shape is not a tuple of sizes"))?,
            _ => return Err(self.err(at, "ndarray shape is not a tuple")),
        };
        let (ty, big) = self.dtype_of(*dtype, at)?;
        let fortran = matches!(self.leaf(*fortran), Some(Value::Bool(true)));
        let raw = match self.leaf(*data) {
            Some(Value::Bytes(b)) => b,
            _ => {
                return Err(self.err(
                    at,
                    "ndarray data is not a bytes object (object arrays are not supported)",
                ));
            }
        };
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if count.and_then(|c| c.checked_mul(ty.size())) != Some(raw.len()) {
            return Err(self.err(
                at,
                format!("ndarray of shape {shape:?} does not match its {} data bytes", raw.len()),
            ));
        }
        let values = npy::decode(raw, ty, big);
        let data = if fortran {
            npy::fortran_to_c(values, &shape)
        } else {
            values
        };
        Ok(npy::Array { shape, data })
    }

    fn run(&mut self) -> Result<usize, ParseError> {
        loop {
            let at = self.cur.pos;
            let op = self
                .cur
                .u8()
                .map_err(|_| self.err(at, "the pickle ends without a STOP opcode"))?;
            match op {
                0x80 => {
                    let v = self.cur.u8()?;
                    if v > 5 {
                        return Err(self.err(at, format!("unsupported pickle protocol {v}")));
                    }
                }
                0x95 => {
                    self.cur.u64_le()?;
                } // FRAME: framing is transparent here
                b'.' => return self.pop(at),
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop(at)?;
                }
                b'1' => {
                    self.pop_mark(at)?;
                }
                b'2' => {
                    let t = self.top(at)?;
                    self.stack.push(t);
                }
                b'N' => {
                    self.push(Node::Leaf(Value::None));
                }
                0x88 => {
                    self.push(Node::Leaf(Value::Bool(true)));
                }
                0x89 => {
                    self.push(Node::Leaf(Value::Bool(false)));
                }
                b'I' => {
                    let t = self.text_line()?;
                    let v = match t {
                        "01" => Value::Bool(true),
                        "00" => Value::Bool(false),
                        _ => Value::Int(t.parse().map_err(|_| self.err(at, format!("bad INT `{t}`")))?),
                    };
                    self.push(Node::Leaf(v));
                }
                b'J' => {
                    let v = self.cur.i32_le()?;
                    self.push(Node::Leaf(Value::Int(v as i64)));
                }
                b'K' => {
                    let v = self.cur.u8()?;
                    self.push(Node::Leaf(Value::Int(v as i64)));
                }
                b'M' => {
                    let v = self.cur.u16_le()?;
                    self.push(Node::Leaf(Value::Int(v as i64)));
                }
                b'L' => {
                    let t = self.text_line()?;
                    let t = t.trim_end_matches('L');
                    let v = t
                        .parse::<i64>()
                        .map(Value::Int)
                        .unwrap_or_else(|_| Value::BigInt(t.as_bytes().to_vec()));
                    self.push(Node::Leaf(v));
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.cur.u8()? as u64
                    } else {
                        self.cur.u32_le()? as u64
                    };
                    let b = self.sized(n)?;
                    let v = if b.len() <= 8 {
                        let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                            0xff
                        } else {
                            0
                        };
                        let mut buf = [fill; 8];
                        buf[..b.len()].copy_from_slice(b);
                        Value::Int(i64::from_le_bytes(buf))
                    } else {
                        Value::BigInt(b.to_vec())
                    };
                    self.push(Node::Leaf(v));
                }
                b'F' => {
                    let t = self.text_line()?;
                    let v = t.parse().map_err(|_| self.err(at, format!("bad FLOAT `{t}`")))?;
                    self.push(Node::Leaf(Value::Float(v)));
                }
                b'G' => {
                    let v = self.cur.f64_be()?;
                    self.push(Node::Leaf(Value::Float(v)));
                }
                b'S' => {
                    let t = self.text_line()?;
                    let s = t.trim_matches(|c| c == '\'' || c == '"').to_string();
                    self.push(Node::Leaf(Value::Str(s)));
                }
                b'T' | b'U' | b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'U' | b'C' => self.cur.u8()? as u64,
                        b'T' | b'B' => self.cur.u32_le()? as u64,
                        _ => self.cur.u64_le()?,
                    };
                    let b = self.sized(n)?;
                    let v = if matches!(op, b'T' | b'U') {
                        // Python 2 str: text when it is UTF-8, else raw bytes.
                        match std::str::from_utf8(b) {
                            Ok(s) => Value::Str(s.to_string()),
                            Err(_) => Value::Bytes(b.to_vec()),
                        }
                    } else {
                        Value::Bytes(b.to_vec())
                    };
                    self.push(Node::Leaf(v));
                }
                b'V' => {
                    let t = self.text_line()?.to_string();
                    self.push(Node::Leaf(Value::Str(t)));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        0x8c => self.cur.u8()? as u64,
                        b'X' => self.cur.u32_le()? as u64,
                        _ => self.cur.u64_le()?,
                    };
                    let b = self.sized(n)?;
                    let s = self.utf8(b, at)?;
                    self.push(Node::Leaf(Value::Str(s)));
                }
                b']' => {
                    self.push(Node::List(Vec::new()));
                }
                b')' => {
                    self.push(Node::Tuple(Vec::new()));
                }
                b'}' => {
                    self.push(Node::Dict(Vec::new()));
                }
                0x8f => {
                    self.push(Node::Set(Vec::new()));
                }
                b'l' => {
                    let items = self.pop_mark(at)?;
                    self.push(Node::List(items));
                }
                b't' => {
                    let items = self.pop_mark(at)?;
                    self.push(Node::Tuple(items));
                }
                0x91 => {
                    let items = self.pop_mark(at)?;
                    self.push(Node::Set(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(self.err(at, "stack underflow"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push(Node::Tuple(items));
                }
                b'd' => {
                    let items = self.pop_mark(at)?;
                    if !items.len().is_multiple_of(2) {
                        return Err(self.err(at, "DICT with an odd number of items"));
                    }
                    let pairs = items.chunks(2).map(|c| (c[0], c[1])).collect();
                    self.push(Node::Dict(pairs));
                }
                b'a' => {
                    let v = self.pop(at)?;
                    let l = self.top(at)?;
                    self.extend_list(l, vec![v], at)?;
                }
                b'e' => {
                    let items = self.pop_mark(at)?;
                    let l = self.top(at)?;
                    self.extend_list(l, items, at)?;
                }
                0x90 => {
                    let items = self.pop_mark(at)?;
                    let s = self.top(at)?;
                    match &mut self.nodes[s] {
                        Node::Set(v) => v.extend(items),
                        _ => return Err(self.err(at, "ADDITEMS on a non-set")),
                    }
                }
                b's' => {
                    let v = self.pop(at)?;
                    let k = self.pop(at)?;
                    let d = self.top(at)?;
                    self.set_items(d, vec![k, v], at)?;
                }
                b'u' => {
                    let items = self.pop_mark(at)?;
                    let d = self.top(at)?;
                    self.set_items(d, items, at)?;
                }
                b'c' => {
                    let module = self.text_line()?.to_string();
                    let name = self.text_line()?.to_string();
                    self.global(module, name);
                }
                0x93 => {
                    let name = self.pop(at)?;
                    let module = self.pop(at)?;
                    let (Some(Value::Str(m)), Some(Value::Str(n))) =
                        (self.leaf(module).cloned(), self.leaf(name).cloned())
                    else {
                        return Err(self.err(at, "STACK_GLOBAL needs two strings"));
                    };
                    self.global(m, n);
                }
                b'R' => {
                    let args = self.pop(at)?;
                    let callable = self.pop(at)?;
                    self.reduce(callable, args, at)?;
                }
                0x81 => {
                    let args = self.pop(at)?;
                    let class = self.pop(at)?;
                    self.reduce(class, args, at)?;
                }
                0x92 => {
                    let _kwargs = self.pop(at)?;
                    let args = self.pop(at)?;
                    let class = self.pop(at)?;
                    self.reduce(class, args, at)?;
                }
                b'b' => {
                    let state = self.pop(at)?;
                    let target = self.top(at)?;
                    self.build(target, state, at)?;
                }
                b'p' => {
                    let t = self.text_line()?;
                    let k = t.parse().map_err(|_| self.err(at, format!("bad PUT `{t}`")))?;
                    self.memo_put(k, at)?;
                }
                b'q' => {
                    let k = self.cur.u8()? as u64;
                    self.memo_put(k, at)?;
                }
                b'r' => {
                    let k = self.cur.u32_le()? as u64;
                    self.memo_put(k, at)?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k, at)?;
                }
                b'g' => {
                    let t = self.text_line()?;
                    let k = t.parse().map_err(|_| self.err(at, format!("bad GET `{t}`")))?;
                    self.memo_get(k, at)?;
                }
                b'h' => {
                    let k = self.cur.u8()? as u64;
                    self.memo_get(k, at)?;
                }
                b'j' => {
                    let k = self.cur.u32_le()? as u64;
                    self.memo_get(k, at)?;
                }
                b'P' | b'Q' => {
                    return Err(self.err(
                        at,
                        "persistent references (torch tensor storages) are not supported: save the data as a numpy array",
                    ));
                }
                other => return Err(self.err(at, format!("unsupported pickle opcode 0x{other:02x}"))),
            }
        }
    }

    fn extend_list(&mut self, list: usize, items: Vec<usize>, at: usize) -> Result<(), ParseError> {
        match &mut self.nodes[list] {
            Node::List(v) => {
                v.extend(items);
                Ok(())
            }
            _ => Err(self.err(at, "APPEND on a non-list")),
        }
    }

    fn set_items(&mut self, dict: usize, items: Vec<usize>, at: usize) -> Result<(), ParseError> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err(at, "SETITEMS with an odd number of items"));
        }
        match &mut self.nodes[dict] {
            Node::Dict(v) => {
                v.extend(items.chunks(2).map(|c| (c[0], c[1])));
                Ok(())
            }
            _ => Err(self.err(at, "SETITEM on a non-dict")),
        }
    }

    fn resolve(&self, id: usize, depth: usize) -> Result<Value, ParseError> {
        if depth > MAX_DEPTH {
            return Err(self.err(self.cur.pos, "object graph too deep (or cyclic)"));
        }
        let r = |i: usize| self.resolve(i, depth + 1);
        Ok(match &self.nodes[id] {
            Node::Leaf(v) => v.clone(),
            Node::List(v) => Value::List(v.iter().map(|&i| r(i)).collect::<Result<_, _>>()?),
            Node::Tuple(v) => Value::Tuple(v.iter().map(|&i| r(i)).collect::<Result<_, _>>()?),
            Node::Set(v) => Value::Set(v.iter().map(|&i| r(i)).collect::<Result<_, _>>()?),
            Node::Dict(v) => Value::Dict(
                v.iter()
                    .map(|&(k, x)| Ok((r(k)?, r(x)?)))
                    .collect::<Result<_, ParseError>>()?,
            ),
            Node::Object { class, args, state } => Value::Object {
                class: Box::new(r(*class)?),
                args: Box::new(r(*args)?),
                state: state.map(r).transpose()?.map(Box::new),
            },
            Node::Dtype { descr, .. } => Value::Str(descr.clone()),
            Node::PendingArray => return Err(self.err(self.cur.pos, "ndarray without its state")),
            Node::Scalar { dtype, data } => {
                let (ty, big) = self.dtype_of(*dtype, self.cur.pos)?;
                match self.leaf(*data) {
                    Some(Value::Bytes(b)) if b.len() == ty.size() => Value::Float(npy::decode(b, ty, big)[0]),
                    _ => return Err(self.err(self.cur.pos, "numpy scalar with malformed data")),
                }
            }
        })
    }
}

/// Unpickles the first pickle in `bytes`, returning the value and the offset just past its
/// STOP opcode (several pickles may follow each other, as in `torch.save` streams).
pub fn parse_at(bytes: &[u8], start: usize) -> Result<(Value, usize), ParseError> {
    let mut m = Machine {
        cur: Cursor::new(bytes),
        nodes: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    };
    m.cur.pos = start;
    let root = m.run()?;
    Ok((m.resolve(root, 0)?, m.cur.pos))
}

/// Unpickles a whole file holding one pickle.
pub fn parse(bytes: &[u8]) -> Result<Value, ParseError> {
    parse_at(bytes, 0).map(|(v, _)| v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn protocol_2_dict_with_shared_memo() {
        // {'a': [1, -2, 3.5], 'b': 'hi', 'c': (True, None)} with the list referenced twice.
        let mut p = vec![
            0x80, 2, b'}', b'q', 0, b'(', b'X', 1, 0, 0, 0, b'a', b']', b'q', 1, b'(', b'K', 1, b'J',
        ];
        p.extend_from_slice(&(-2i32).to_le_bytes());
        p.push(b'G');
        p.extend_from_slice(&3.5f64.to_be_bytes());
        p.extend_from_slice(&[
            b'e', b'X', 1, 0, 0, 0, b'b', 0x8c, 2, b'h', b'i', b'X', 1, 0, 0, 0, b'c', 0x88, b'N', 0x86,
        ]);
        p.extend_from_slice(&[b'X', 1, 0, 0, 0, b'd', b'h', 1, b'u', b'.']);
        let v = parse(&p).unwrap();
        let a = v.get("a").unwrap().as_seq().unwrap();
        assert_eq!(a, &[Value::Int(1), Value::Int(-2), Value::Float(3.5)]);
        assert_eq!(v.get("d"), v.get("a"));
        assert_eq!(v.get("b").unwrap().as_str(), Some("hi"));
        assert_eq!(v.get("c"), Some(&Value::Tuple(vec![Value::Bool(true), Value::None])));
    }

    #[test]
    fn malformed_pickles_are_errors() {
        assert!(parse(&[0x80, 2, b'K']).is_err());
        assert!(parse(&[0x80, 2, b'e', b'.']).is_err());
        assert!(parse(&[0x80, 2, b'h', 7, b'.']).is_err());
        assert!(parse(&[0x80, 2, b'X', 0xff, 0xff, 0xff, 0x7f]).is_err());
        assert!(parse(&[0x80, 9]).is_err());
        assert!(
            parse(&[0x80, 2, b'N', b'Q', b'.'])
                .unwrap_err()
                .message
                .contains("persistent")
        );
        assert!(parse(&[]).is_err());
        assert!(parse(&[0x80, 2, b'(', b'0', b'.']).is_err());
    }
}
