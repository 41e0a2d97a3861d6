//! Reads a PyTorch zip checkpoint (`pytorch_model.bin`, what `torch.save` writes since
//! torch 1.6) without Python or libtorch, and writes its tensors as safetensors.
//!
//! The format: a zip archive whose entries sit under one folder (`archive/`, or the file's
//! stem such as `pytorch_model/`): `data.pkl`, a pickle of the state dict whose tensors name
//! their storages by persistent id, and `data/<key>`, each storage's raw bytes (stored, not
//! compressed), in the byte order `byteorder` names (little when absent).
//!
//! The pickle is read by a small interpreter that builds only what a state dict is made of,
//! so that loading a checkpoint never runs code it names (as Python's `pickle` would):
//! - opcodes of protocols 0–5 for None, booleans, integers, floats, strings, bytes, tuples,
//!   lists, dicts, the memo, marks, `GLOBAL`/`STACK_GLOBAL`, `REDUCE`, `BUILD`, `NEWOBJ`
//!   and `BINPERSID`;
//! - callables: `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2` and
//!   `_rebuild_tensor`, `_rebuild_parameter` and `_rebuild_parameter_with_state`; any other
//!   becomes an opaque value, an error only where a tensor was expected;
//! - persistent ids `('storage', torch.<Type>Storage, key, location, numel)` for the
//!   float, half, bfloat16, double, long, int, short, char, byte and bool storages.
//!
//! Anything else (the legacy pre-1.6 format, TorchScript archives, a top level that is not
//! a dict of tensors, other opcodes) fails with a message that names the file and what was
//! found.

use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use safetensors::Dtype;

/// What can go wrong reading or converting a PyTorch checkpoint.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TorchZipError {
    #[error("cannot read {}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: not a PyTorch zip checkpoint: {reason}", path.display())]
    Format { path: PathBuf, reason: String },
    #[error(
        "{}: {reason} (this reader supports the state dicts torch.save writes since torch 1.6; \
         convert other checkpoints once with Python: torch.load, then safetensors.torch.save_file)",
        path.display()
    )]
    Unsupported { path: PathBuf, reason: String },
}

/// One tensor of a checkpoint: where its elements lie in which storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// The storage's key: its bytes are the entry `<folder>/data/<key>`.
    pub storage: String,
    /// Offset and strides in elements.
    pub offset: usize,
    pub stride: Vec<usize>,
}

/// A PyTorch zip checkpoint holding a state dict, read up to its tensors' descriptions.
#[derive(Debug)]
pub struct TorchCheckpoint {
    path: PathBuf,
    folder: String,
    big_endian: bool,
    tensors: Vec<TorchTensor>,
    /// Each storage's dtype and length in elements, as the pickle declares them.
    storages: BTreeMap<String, (Dtype, usize)>,
}

fn element_size(d: Dtype) -> usize {
    match d {
        Dtype::BOOL | Dtype::U8 | Dtype::I8 => 1,
        Dtype::I16 | Dtype::U16 | Dtype::F16 | Dtype::BF16 => 2,
        Dtype::I32 | Dtype::U32 | Dtype::F32 => 4,
        _ => 8,
    }
}

fn storage_dtype(name: &str) -> Option<Dtype> {
    Some(match name {
        "FloatStorage" => Dtype::F32,
        "HalfStorage" => Dtype::F16,
        "BFloat16Storage" => Dtype::BF16,
        "DoubleStorage" => Dtype::F64,
        "LongStorage" => Dtype::I64,
        "IntStorage" => Dtype::I32,
        "ShortStorage" => Dtype::I16,
        "CharStorage" => Dtype::I8,
        "ByteStorage" => Dtype::U8,
        "BoolStorage" => Dtype::BOOL,
        _ => return None,
    })
}

impl TorchCheckpoint {
    /// Opens `path` and reads its pickle.
    pub fn open(path: &Path) -> Result<TorchCheckpoint, TorchZipError> {
        let io = |e: std::io::Error| TorchZipError::Io { path: path.to_path_buf(), source: e };
        let format = |reason: String| TorchZipError::Format { path: path.to_path_buf(), reason };
        let unsupported = |reason: String| TorchZipError::Unsupported { path: path.to_path_buf(), reason };

        let mut file = File::open(path).map_err(io)?;
        let mut magic = [0u8; 4];
        let n = file.read(&mut magic).map_err(io)?;
        if n < 4 || &magic != b"PK\x03\x04" {
            // The legacy format starts with a pickled magic number (protocol 2: 0x80 0x02).
            return Err(if n >= 2 && magic[0] == 0x80 {
                unsupported("this is the legacy (pre-1.6) torch.save format, not a zip archive".into())
            } else {
                format(format!("it does not start like a zip archive (first bytes {:02x?})", &magic[..n]))
            });
        }
        let mut zip = zip::ZipArchive::new(BufReader::new(File::open(path).map_err(io)?))
            .map_err(|e| format(format!("unreadable zip archive: {e}")))?;
        let names: Vec<String> = zip.file_names().map(str::to_string).collect();
        let pickles: Vec<&String> =
            names.iter().filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1).collect();
        if names.iter().any(|n| n.ends_with("/constants.pkl") || n.contains("/code/")) {
            return Err(unsupported("this is a TorchScript archive (torch.jit.save), not a state dict".into()));
        }
        let pickle_name = match pickles.as_slice() {
            [one] => (*one).clone(),
            [] => return Err(format("the archive has no <folder>/data.pkl".into())),
            _ => return Err(format(format!("the archive has {} data.pkl entries", pickles.len()))),
        };
        let folder = pickle_name.trim_end_matches("data.pkl").to_string();
        let mut read_entry = |name: &str| -> Result<Option<Vec<u8>>, TorchZipError> {
            match zip.by_name(name) {
                Ok(mut f) => {
                    let mut v = Vec::with_capacity(f.size() as usize);
                    f.read_to_end(&mut v).map_err(|e| format(format!("entry {name}: {e}")))?;
                    Ok(Some(v))
                }
                Err(zip::result::ZipError::FileNotFound) => Ok(None),
                Err(e) => Err(format(format!("entry {name}: {e}"))),
            }
        };
        let big_endian = match read_entry(&format!("{folder}byteorder"))? {
            None => false,
            Some(b) => match String::from_utf8_lossy(&b).trim() {
                "little" => false,
                "big" => true,
                other => return Err(format(format!("{folder}byteorder says {other:?}"))),
            },
        };
        let pickle = read_entry(&pickle_name)?.unwrap_or_default();
        let top = Unpickler::new(&pickle).run().map_err(|e| match e {
            PickleError::Unsupported(r) => unsupported(format!("{pickle_name}: {r}")),
            PickleError::Malformed(r) => format(format!("{pickle_name}: {r}")),
        })?;

        let entries = match top {
            Value::Dict(d) => d,
            other => return Err(unsupported(format!("{pickle_name} holds {}, not a state dict", other.describe()))),
        };
        let mut tensors = Vec::new();
        let mut storages: BTreeMap<String, (Dtype, usize)> = BTreeMap::new();
        for (k, v) in entries.borrow().iter() {
            let Value::Str(name) = k else {
                return Err(unsupported(format!("a state-dict key is {}, not a string", k.describe())));
            };
            let t = match v {
                Value::Tensor(t) => t,
                other => {
                    return Err(unsupported(format!(
                        "`{name}` is {}, not a tensor (a checkpoint that wraps its state dict, such as \
                         {{\"state_dict\": …}}, is not a Hugging Face weights file)",
                        other.describe()
                    )))
                }
            };
            let s = &t.storage;
            match storages.get(&s.key) {
                Some(&(d, _)) if d != s.dtype => {
                    return Err(format(format!("storage {} is declared with two dtypes", s.key)));
                }
                _ => {
                    storages.insert(s.key.clone(), (s.dtype, s.numel));
                }
            }
            let shape = t.size.clone();
            let numel: usize = shape.iter().product();
            if numel > 0 {
                let last = t.offset + shape.iter().zip(&t.stride).map(|(n, s)| (n - 1) * s).sum::<usize>();
                if last >= s.numel {
                    return Err(format(format!(
                        "`{name}` {shape:?} reaches element {last} of storage {}, which has {}",
                        s.key, s.numel
                    )));
                }
            }
            tensors.push(TorchTensor {
                name: name.clone(),
                dtype: s.dtype,
                shape,
                storage: s.key.clone(),
                offset: t.offset,
                stride: t.stride.clone(),
            });
        }
        Ok(TorchCheckpoint { path: path.to_path_buf(), folder, big_endian, tensors, storages })
    }

    /// The tensors, in the state dict's order.
    pub fn tensors(&self) -> &[TorchTensor] {
        &self.tensors
    }

    /// Writes every tensor, contiguous and little-endian, to a safetensors file at `out`
    /// (with the metadata `format: pt` that `transformers` expects), one storage read at a
    /// time. Tensors that share a storage are written as copies.
    pub fn write_safetensors(&self, out: &Path) -> Result<(), TorchZipError> {
        let io = |e: std::io::Error| TorchZipError::Io { path: self.path.clone(), source: e };
        let format = |reason: String| TorchZipError::Format { path: self.path.clone(), reason };
        let mut zip = zip::ZipArchive::new(BufReader::new(File::open(&self.path).map_err(io)?))
            .map_err(|e| format(format!("unreadable zip archive: {e}")))?;
        let mut by_storage: HashMap<&str, Vec<&TorchTensor>> = HashMap::new();
        for t in &self.tensors {
            by_storage.entry(t.storage.as_str()).or_default().push(t);
        }
        let mut views: Vec<(String, Owned)> = Vec::with_capacity(self.tensors.len());
        for (key, &(dtype, numel)) in &self.storages {
            let entry = format!("{}data/{key}", self.folder);
            let mut bytes = Vec::new();
            zip.by_name(&entry)
                .map_err(|e| format(format!("storage entry {entry}: {e}")))?
                .read_to_end(&mut bytes)
                .map_err(|e| format(format!("storage entry {entry}: {e}")))?;
            let esize = element_size(dtype);
            if bytes.len() < numel * esize {
                return Err(format(format!(
                    "storage entry {entry} has {} bytes; the pickle declares {numel} elements of {esize} bytes",
                    bytes.len()
                )));
            }
            if self.big_endian && esize > 1 {
                bytes.chunks_exact_mut(esize).for_each(|c| c.reverse());
            }
            for t in by_storage.remove(key.as_str()).unwrap_or_default() {
                views.push((t.name.clone(), Owned { dtype, shape: t.shape.clone(), data: gather(&bytes, esize, t) }));
            }
        }
        let metadata = Some(HashMap::from([("format".to_string(), "pt".to_string())]));
        safetensors::tensor::serialize_to_file(views, &metadata, out).map_err(|e| TorchZipError::Io {
            path: out.to_path_buf(),
            source: std::io::Error::other(format!("writing safetensors: {e:?}")),
        })
    }
}

/// A tensor's elements in row-major order, copied out of its storage's bytes.
fn gather(storage: &[u8], esize: usize, t: &TorchTensor) -> Vec<u8> {
    let numel: usize = t.shape.iter().product();
    let mut contiguous = vec![0usize; t.shape.len()];
    let mut acc = 1;
    for (i, &n) in t.shape.iter().enumerate().rev() {
        contiguous[i] = acc;
        acc *= n;
    }
    let dense = t.shape.iter().zip(&t.stride).zip(&contiguous).all(|((&n, &s), &c)| n <= 1 || s == c);
    if dense {
        return storage[t.offset * esize..(t.offset + numel) * esize].to_vec();
    }
    let mut out = Vec::with_capacity(numel * esize);
    let mut index = vec![0usize; t.shape.len()];
    for _ in 0..numel {
        let at = t.offset + index.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&storage[at * esize..(at + 1) * esize]);
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < t.shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    out
}

struct Owned {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl safetensors::View for Owned {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

// ---------------------------------------------------------------------------------------
// The pickle subset.

#[derive(Debug)]
enum PickleError {
    Unsupported(String),
    Malformed(String),
}

#[derive(Debug, Clone, PartialEq)]
struct StorageRef {
    dtype: Dtype,
    key: String,
    numel: usize,
}

#[derive(Debug, Clone, PartialEq)]
struct TensorRef {
    storage: StorageRef,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

type Shared<T> = Rc<RefCell<T>>;

#[derive(Debug, Clone)]
enum Value {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Rc<Vec<u8>>),
    Tuple(Rc<Vec<Value>>),
    List(Shared<Vec<Value>>),
    Dict(Shared<Vec<(Value, Value)>>),
    Global(Rc<(String, String)>),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
    /// What an unknown callable returned: its name only.
    Opaque(Rc<String>),
}

impl Value {
    fn describe(&self) -> String {
        match self {
            Value::Mark => "a mark".into(),
            Value::None => "None".into(),
            Value::Bool(b) => format!("the boolean {b}"),
            Value::Int(i) => format!("the integer {i}"),
            Value::Float(f) => format!("the float {f}"),
            Value::Str(s) => format!("the string {s:?}"),
            Value::Bytes(b) => format!("{} bytes", b.len()),
            Value::Tuple(t) => format!("a tuple of {}", t.len()),
            Value::List(l) => format!("a list of {}", l.borrow().len()),
            Value::Dict(d) => format!("a dict of {}", d.borrow().len()),
            Value::Global(g) => format!("{}.{}", g.0, g.1),
            Value::Storage(s) => format!("storage {}", s.key),
            Value::Tensor(_) => "a tensor".into(),
            Value::Opaque(name) => format!("an object made by {name}"),
        }
    }
}

struct Unpickler<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
}

fn malformed<T>(reason: impl Into<String>) -> Result<T, PickleError> {
    Err(PickleError::Malformed(reason.into()))
}

fn usize_of(v: &Value, what: &str) -> Result<usize, PickleError> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as usize),
        other => malformed(format!("{what} is {}, not a non-negative integer", other.describe())),
    }
}

fn usizes_of(v: &Value, what: &str) -> Result<Vec<usize>, PickleError> {
    match v {
        Value::Tuple(items) => items.iter().map(|x| usize_of(x, what)).collect(),
        other => malformed(format!("{what} is {}, not a tuple", other.describe())),
    }
}

impl<'a> Unpickler<'a> {
    fn new(data: &'a [u8]) -> Self {
        Unpickler { data, pos: 0, stack: Vec::new(), memo: HashMap::new() }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if self.data.len() - self.pos < n {
            return malformed(format!("the pickle ends inside an opcode's argument at byte {}", self.pos));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return malformed("a text argument has no end of line");
        };
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).or_else(|_| malformed("a text argument is not UTF-8"))
    }

    fn string(&mut self, n: usize) -> Result<Value, PickleError> {
        let b = self.take(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(s.to_string())),
            Err(_) => malformed("a string is not UTF-8"),
        }
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        match self.stack.pop() {
            Some(Value::Mark) | None => malformed(format!("the stack runs empty at byte {}", self.pos)),
            Some(v) => Ok(v),
        }
    }

    /// The values above the topmost mark, which is removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let Some(at) = self.stack.iter().rposition(|v| matches!(v, Value::Mark)) else {
            return malformed(format!("no mark on the stack at byte {}", self.pos));
        };
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }

    fn top(&mut self) -> Result<&mut Value, PickleError> {
        match self.stack.last_mut() {
            Some(Value::Mark) | None => malformed(format!("the stack runs empty at byte {}", self.pos)),
            Some(v) => Ok(v),
        }
    }

    fn memo_get(&self, i: u32) -> Result<Value, PickleError> {
        self.memo.get(&i).cloned().map_or_else(|| malformed(format!("memo entry {i} is read before it is written")), Ok)
    }

    fn memo_put(&mut self, i: u32) -> Result<(), PickleError> {
        let v = self.top()?.clone();
        self.memo.insert(i, v);
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        if !items.len().is_multiple_of(2) {
            return malformed("SETITEMS with an odd number of values");
        }
        let Value::Dict(d) = self.top()?.clone() else {
            return Err(PickleError::Unsupported("items set on something that is not a dict".into()));
        };
        let mut d = d.borrow_mut();
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            match d.iter_mut().find(|(x, _)| matches!((x, &k), (Value::Str(a), Value::Str(b)) if a == b)) {
                Some(slot) => slot.1 = v,
                None => d.push((k, v)),
            }
        }
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        let Value::List(l) = self.top()?.clone() else {
            return Err(PickleError::Unsupported("items appended to something that is not a list".into()));
        };
        l.borrow_mut().extend(items);
        Ok(())
    }

    fn reduce(&mut self, callable: Value, args: Value) -> Result<Value, PickleError> {
        let Value::Global(g) = &callable else {
            return Err(PickleError::Unsupported(format!("REDUCE calls {}", callable.describe())));
        };
        let Value::Tuple(args) = args else {
            return malformed(format!("REDUCE arguments are {}, not a tuple", args.describe()));
        };
        let name = format!("{}.{}", g.0, g.1);
        Ok(match name.as_str() {
            "collections.OrderedDict" => match args.first() {
                None => Value::Dict(Rc::new(RefCell::new(Vec::new()))),
                Some(Value::List(pairs)) => {
                    let mut d = Vec::new();
                    for p in pairs.borrow().iter() {
                        match p {
                            Value::Tuple(kv) if kv.len() == 2 => d.push((kv[0].clone(), kv[1].clone())),
                            other => return malformed(format!("OrderedDict item is {}", other.describe())),
                        }
                    }
                    Value::Dict(Rc::new(RefCell::new(d)))
                }
                Some(other) => return malformed(format!("OrderedDict of {}", other.describe())),
            },
            "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor" => {
                if args.len() < 4 {
                    return malformed(format!("{name} with {} arguments", args.len()));
                }
                let Value::Storage(storage) = &args[0] else {
                    return malformed(format!("{name} of {}, not a storage", args[0].describe()));
                };
                let size = usizes_of(&args[2], "a tensor's size")?;
                let stride = usizes_of(&args[3], "a tensor's stride")?;
                if size.len() != stride.len() {
                    return malformed(format!("a tensor of size {size:?} has strides {stride:?}"));
                }
                Value::Tensor(Rc::new(TensorRef {
                    storage: (**storage).clone(),
                    offset: usize_of(&args[1], "a tensor's storage offset")?,
                    size,
                    stride,
                }))
            }
            "torch._utils._rebuild_parameter" | "torch._utils._rebuild_parameter_with_state" => match args.first() {
                Some(t @ Value::Tensor(_)) => t.clone(),
                _ => return malformed(format!("{name} of something that is not a tensor")),
            },
            _ => Value::Opaque(Rc::new(name)),
        })
    }

    fn persistent_load(&mut self, pid: Value) -> Result<Value, PickleError> {
        let Value::Tuple(t) = &pid else {
            return Err(PickleError::Unsupported(format!("a persistent id that is {}", pid.describe())));
        };
        match t.as_slice() {
            [Value::Str(kind), Value::Global(ty), Value::Str(key), _location, numel] if kind == "storage" => {
                let Some(dtype) = storage_dtype(&ty.1).filter(|_| ty.0 == "torch") else {
                    return Err(PickleError::Unsupported(format!(
                        "storage type {}.{} (supported: float, half, bfloat16, double, long, int, short, char, \
                         byte and bool storages)",
                        ty.0, ty.1
                    )));
                };
                Ok(Value::Storage(Rc::new(StorageRef {
                    dtype,
                    key: key.clone(),
                    numel: usize_of(numel, "a storage's length")?,
                })))
            }
            _ => Err(PickleError::Unsupported(format!("a persistent id {t:?} that is not a storage"))),
        }
    }

    fn run(mut self) -> Result<Value, PickleError> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(PickleError::Unsupported(format!("pickle protocol {proto}")));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Value::Mark),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes"));
                    self.stack.push(Value::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.take(2)?.try_into().expect("2 bytes"));
                    self.stack.push(Value::Int(v as i64));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    if n > 8 {
                        return Err(PickleError::Unsupported(format!("an integer of {n} bytes")));
                    }
                    let mut v: i64 = if b.last().is_some_and(|&x| x & 0x80 != 0) { -1 } else { 0 };
                    for &x in b.iter().rev() {
                        v = (v << 8) | x as i64;
                    }
                    self.stack.push(Value::Int(v));
                }
                b'I' => {
                    let v = match self.line()? {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        s => Value::Int(s.parse().or_else(|_| malformed(format!("INT {s:?}")))?),
                    };
                    self.stack.push(v);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take(8)?.try_into().expect("8 bytes"));
                    self.stack.push(Value::Float(v));
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                0x8c | b'U' => {
                    let n = self.u8()? as usize;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                0x8d => {
                    let n = self.u64()? as usize;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                b'C' | b'B' | 0x8e => {
                    let n = match op {
                        b'C' => self.u8()? as usize,
                        b'B' => self.u32()? as usize,
                        _ => self.u64()? as usize,
                    };
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Value::Bytes(Rc::new(b)));
                }
                b')' => self.stack.push(Value::Tuple(Rc::new(Vec::new()))),
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n
                        || self.stack[self.stack.len() - n..].iter().any(|v| matches!(v, Value::Mark))
                    {
                        return malformed(format!("TUPLE{n} on a short stack at byte {at}"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                b']' => self.stack.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::List(Rc::new(RefCell::new(items))));
                }
                b'}' => self.stack.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
                b'd' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Dict(Rc::new(RefCell::new(Vec::new()))));
                    self.set_items(items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(i)?;
                }
                b'p' => {
                    let i = self.line()?.parse().or_else(|_| malformed("PUT with a bad index"))?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.u8()? as u32;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'j' => {
                    let i = self.u32()?;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'g' => {
                    let i = self.line()?.parse().or_else(|_| malformed("GET with a bad index"))?;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.stack.push(Value::Global(Rc::new((module, name))));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Value::Global(Rc::new((m, n)))),
                        _ => return malformed("STACK_GLOBAL of something other than two strings"),
                    }
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.stack.push(v);
                }
                0x81 => {
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    self.stack.push(Value::Opaque(Rc::new(cls.describe())));
                }
                b'b' => {
                    // BUILD: the state of the object below. An OrderedDict's is its
                    // attributes (a state dict's `_metadata`), which a reader of tensors
                    // does not need; other objects stay opaque.
                    self.pop()?;
                    self.top()?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent_load(pid)?;
                    self.stack.push(v);
                }
                other => {
                    return Err(PickleError::Unsupported(format!(
                        "pickle opcode 0x{other:02x} at byte {at} is outside the subset this reader supports"
                    )))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unpickle(bytes: &[u8]) -> Result<Value, PickleError> {
        Unpickler::new(bytes).run()
    }

    /// A protocol-2 pickle of `OrderedDict(w=_rebuild_tensor_v2(storage '0' float of 6,
    /// offset 1, size (2, 2), stride (1, 2), False, OrderedDict()))` as torch.save writes it.
    fn state_dict_pickle() -> Vec<u8> {
        let mut p = vec![0x80, 2];
        p.extend(b"ccollections\nOrderedDict\nq\x00)Rq\x01(X\x01\x00\x00\x00w");
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\nq\x02((X\x07\x00\x00\x00storage");
        p.extend(b"ctorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x06tQ");
        p.extend(b"K\x01K\x02K\x02\x86K\x01K\x02\x86\x89h\x00)RtRu");
        p.extend(b"}X\x09\x00\x00\x00_metadatah\x00)Rsb.");
        p
    }

    #[test]
    fn a_state_dict_pickle_gives_its_tensors() {
        let Value::Dict(d) = unpickle(&state_dict_pickle()).unwrap() else { panic!("not a dict") };
        let d = d.borrow();
        assert_eq!(d.len(), 1);
        let (Value::Str(k), Value::Tensor(t)) = &d[0] else { panic!("{d:?}") };
        assert_eq!(k, "w");
        assert_eq!(t.storage, StorageRef { dtype: Dtype::F32, key: "0".into(), numel: 6 });
        assert_eq!((t.offset, t.size.clone(), t.stride.clone()), (1, vec![2, 2], vec![1, 2]));
    }

    #[test]
    fn strided_tensors_are_gathered_in_row_major_order() {
        // Storage [0, 1, 2, 3, 4, 5] as u8; offset 1, size (2, 2), stride (1, 2):
        // rows [1, 3] and [2, 4].
        let t = TorchTensor {
            name: "w".into(),
            dtype: Dtype::U8,
            shape: vec![2, 2],
            storage: "0".into(),
            offset: 1,
            stride: vec![1, 2],
        };
        assert_eq!(gather(&[0, 1, 2, 3, 4, 5], 1, &t), vec![1, 3, 2, 4]);
        let t = TorchTensor { stride: vec![2, 1], ..t };
        assert_eq!(gather(&[0, 1, 2, 3, 4, 5], 1, &t), vec![1, 2, 3, 4]);
    }

    #[test]
    fn code_is_never_run_and_unknown_things_are_named() {
        // An object made by os.system is opaque, and as a state-dict value it is refused
        // by name (TorchCheckpoint::open); an unknown opcode is refused with its offset.
        let v = unpickle(b"\x80\x02cos\nsystem\nX\x02\x00\x00\x00ls\x85R.").unwrap();
        assert_eq!(v.describe(), "an object made by os.system");
        let Err(PickleError::Unsupported(m)) = unpickle(b"\x80\x02\x82\x01.") else { panic!() };
        assert!(m.contains("0x82") && m.contains("byte 2"), "{m}");
        let Err(PickleError::Unsupported(m)) = unpickle(
            b"\x80\x02(X\x07\x00\x00\x00storagecnumpy\nfloat32\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQ.",
        ) else {
            panic!()
        };
        assert!(m.contains("numpy.float32"), "{m}");
    }

    #[test]
    fn truncated_pickles_are_malformed() {
        let p = state_dict_pickle();
        for cut in [1, 10, 40, p.len() - 1] {
            assert!(matches!(unpickle(&p[..cut]), Err(PickleError::Malformed(_))), "cut at {cut}");
        }
    }

    #[test]
    fn files_that_are_not_zip_checkpoints_are_named() {
        let dir = std::env::temp_dir().join(format!("gaze-torch-zip-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let legacy = dir.join("legacy.bin");
        std::fs::write(&legacy, [0x80, 0x02, 0x8a, 0x0a]).unwrap();
        let e = TorchCheckpoint::open(&legacy).unwrap_err();
        assert!(e.to_string().contains("legacy") && e.to_string().contains("legacy.bin"), "{e}");
        let html = dir.join("page.bin");
        std::fs::write(&html, b"<html>").unwrap();
        let e = TorchCheckpoint::open(&html).unwrap_err();
        assert!(e.to_string().contains("page.bin") && e.to_string().contains("zip"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
