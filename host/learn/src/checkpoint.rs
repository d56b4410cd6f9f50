//! Checkpoints as safetensors files: named f32/f64/u16 tensors plus string metadata, written atomically
//! (temporary file, then rename) so a crash never leaves a half-written checkpoint. Python opens them
//! with `safetensors.numpy.load_file`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::LearnError;

/// Data of one tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    /// 32-bit floats (weights).
    F32(Vec<f32>),
    /// 64-bit floats (statistics that must round-trip exactly).
    F64(Vec<f64>),
    /// 16-bit unsigned integers (event counts).
    U16(Vec<u16>),
}

impl Data {
    /// Number of values.
    fn len(&self) -> usize {
        match self {
            Data::F32(v) => v.len(),
            Data::F64(v) => v.len(),
            Data::U16(v) => v.len(),
        }
    }

    /// Bytes per value (also the value's alignment in the file).
    fn value_bytes(&self) -> usize {
        match self {
            Data::F32(_) => 4,
            Data::F64(_) => 8,
            Data::U16(_) => 2,
        }
    }
}

/// A tensor: shape and row-major data.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    /// Shape.
    pub shape: Vec<usize>,
    /// Data, `shape.iter().product()` values.
    pub data: Data,
}

/// Named tensors and metadata of one checkpoint file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint {
    /// Tensors by name.
    pub tensors: BTreeMap<String, Entry>,
    /// String metadata (format, version, network specs, counters).
    pub metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Adds an f32 tensor.
    pub fn put_f32(&mut self, name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) {
        self.tensors.insert(name.into(), Entry { shape, data: Data::F32(data) });
    }

    /// Adds an f64 tensor.
    pub fn put_f64(&mut self, name: impl Into<String>, data: Vec<f64>) {
        self.tensors.insert(name.into(), Entry { shape: vec![data.len()], data: Data::F64(data) });
    }

    /// Adds a u16 tensor.
    pub fn put_u16(&mut self, name: impl Into<String>, data: Vec<u16>) {
        self.tensors.insert(name.into(), Entry { shape: vec![data.len()], data: Data::U16(data) });
    }

    /// Data of an f32 tensor.
    pub fn f32s(&self, name: &str) -> Result<Vec<f32>, LearnError> {
        match self.tensors.get(name).map(|e| &e.data) {
            Some(Data::F32(v)) => Ok(v.clone()),
            _ => Err(LearnError::MissingTensor(format!("{name} (f32)"))),
        }
    }

    /// Data of an f64 tensor.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, LearnError> {
        match self.tensors.get(name).map(|e| &e.data) {
            Some(Data::F64(v)) => Ok(v.clone()),
            _ => Err(LearnError::MissingTensor(format!("{name} (f64)"))),
        }
    }

    /// Data of a u16 tensor.
    pub fn u16s(&self, name: &str) -> Result<Vec<u16>, LearnError> {
        match self.tensors.get(name).map(|e| &e.data) {
            Some(Data::U16(v)) => Ok(v.clone()),
            _ => Err(LearnError::MissingTensor(format!("{name} (u16)"))),
        }
    }

    /// Adds every variable of `vs` (trainable and buffers such as BatchNorm statistics) under its name.
    pub fn put_vars(&mut self, vs: &tch::nn::VarStore) {
        for (name, t) in vs.variables() {
            self.put_f32(name, t.size().iter().map(|&s| s as usize).collect(), crate::mlp::tensor_to_vec(&t));
        }
    }

    /// Copies the tensors named like the variables of `vs` into them; shapes must match.
    pub fn load_vars(&self, vs: &tch::nn::VarStore) -> Result<(), LearnError> {
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                let data = self.f32s(&name)?;
                if data.len() != t.numel() {
                    return Err(LearnError::Shape { name, expected: t.numel(), got: data.len() });
                }
                t.copy_(&tch::Tensor::from_slice(&data).reshape(t.size()).to_device(t.device()));
            }
            Ok(())
        })
    }

    /// A metadata value parsed as `T`, or a [`LearnError::Checkpoint`] naming the key.
    pub fn meta_parse<T: std::str::FromStr>(&self, path: &Path, key: &str) -> Result<T, LearnError> {
        self.meta(path, key)?.parse().map_err(|_| LearnError::Checkpoint {
            path: path.to_path_buf(),
            why: format!("metadata `{key}` is malformed"),
        })
    }

    /// A metadata value, or a [`LearnError::Checkpoint`] naming the missing key.
    pub fn meta(&self, path: &Path, key: &str) -> Result<&str, LearnError> {
        self.metadata.get(key).map(String::as_str).ok_or_else(|| LearnError::Checkpoint {
            path: path.to_path_buf(),
            why: format!("metadata key `{key}` is missing"),
        })
    }

    /// Writes the checkpoint to `path` atomically, streaming the tensors' bytes to the file (no copy of
    /// the whole file in memory: a DAgger buffer checkpoint is half a gigabyte).
    pub fn save(&self, path: &Path) -> Result<(), LearnError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: path.to_path_buf(), source })?;
        }
        let order = self.file_order();
        let header = self.header(&order).map_err(|e| self.bad(path, e))?;
        write_atomic_with(path, |f| {
            f.write_all(&(header.len() as u64).to_le_bytes())?;
            f.write_all(&header)?;
            for (_, e) in &order {
                match &e.data {
                    Data::F32(v) => write_le(f, v, f32::to_le_bytes)?,
                    Data::F64(v) => write_le(f, v, f64::to_le_bytes)?,
                    Data::U16(v) => write_le(f, v, u16::to_le_bytes)?,
                }
            }
            Ok(())
        })
    }

    /// The tensors in the order the safetensors crate lays them out: by descending alignment, then name.
    fn file_order(&self) -> Vec<(&String, &Entry)> {
        let mut order: Vec<_> = self.tensors.iter().collect();
        order.sort_by_key(|(_, e)| std::cmp::Reverse(e.data.value_bytes()));
        order
    }

    /// The JSON header of the file with the tensors at `order`'s offsets: every key sorted (the crate
    /// writes `HashMap` order, which changes from run to run, so the same checkpoint is the same bytes),
    /// padded with spaces so the data starts 8-byte aligned, as the crate pads it.
    fn header(&self, order: &[(&String, &Entry)]) -> Result<Vec<u8>, String> {
        let mut header = BTreeMap::new();
        let mut offset = 0usize;
        for (name, e) in order {
            if e.shape.iter().product::<usize>() != e.data.len() {
                return Err(format!("tensor `{name}` has shape {:?} but {} values", e.shape, e.data.len()));
            }
            let end = offset + e.data.len() * e.data.value_bytes();
            let dtype = match e.data {
                Data::F32(_) => "F32",
                Data::F64(_) => "F64",
                Data::U16(_) => "U16",
            };
            let info = serde_json::json!({ "dtype": dtype, "shape": e.shape, "data_offsets": [offset, end] });
            header.insert((*name).clone(), info);
            offset = end;
        }
        if !self.metadata.is_empty() {
            let meta = self.metadata.iter().map(|(k, v)| (k.clone(), serde_json::Value::from(v.as_str())));
            header.insert("__metadata__".into(), serde_json::Value::Object(meta.collect()));
        }
        let mut header = serde_json::to_vec(&header).map_err(|e| format!("header: {e}"))?;
        header.resize(header.len().next_multiple_of(8), b' ');
        Ok(header)
    }

    /// Reads a checkpoint; any malformed content is a [`LearnError::Checkpoint`].
    pub fn load(path: &Path) -> Result<Self, LearnError> {
        let bytes = std::fs::read(path).map_err(|source| LearnError::Io { path: path.to_path_buf(), source })?;
        let bad = |why: String| LearnError::Checkpoint { path: path.to_path_buf(), why };
        let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("not a safetensors file ({e:?})")))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("{e:?}")))?;
        let metadata = header.metadata().clone().unwrap_or_default().into_iter().collect();
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let raw = view.data();
            let data = match view.dtype() {
                Dtype::F32 => {
                    Data::F32(raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
                }
                Dtype::F64 => {
                    Data::F64(raw.chunks_exact(8).map(|c| f64::from_le_bytes(core::array::from_fn(|i| c[i]))).collect())
                }
                Dtype::U16 => Data::U16(raw.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()),
                other => {
                    return Err(bad(format!("tensor `{name}` has dtype {other:?}; only F32, F64 and U16 are used")));
                }
            };
            tensors.insert(name, Entry { shape: view.shape().to_vec(), data });
        }
        Ok(Self { tensors, metadata })
    }

    fn bad(&self, path: &Path, why: String) -> LearnError {
        LearnError::Checkpoint { path: path.to_path_buf(), why }
    }
}

/// Writes `values` little-endian to `f`, a block at a time.
fn write_le<T: Copy, const N: usize>(
    f: &mut impl Write,
    values: &[T],
    to_le: impl Fn(T) -> [u8; N],
) -> std::io::Result<()> {
    let mut block = vec![0u8; 1 << 16];
    for chunk in values.chunks(block.len() / N) {
        let bytes = &mut block[..chunk.len() * N];
        for (o, &x) in bytes.chunks_exact_mut(N).zip(chunk) {
            o.copy_from_slice(&to_le(x));
        }
        f.write_all(bytes)?;
    }
    Ok(())
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through `<path>.tmp` and a rename, so a crash never leaves a torn file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), LearnError> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Writes the file `write` produces to `path` through `<path>.tmp` and a rename.
fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), LearnError> {
    let tmp = tmp_path(path);
    let written = File::create(&tmp).and_then(|f| {
        let mut f = BufWriter::new(f);
        write(&mut f)?;
        f.flush()
    });
    written.map_err(|source| LearnError::Io { path: tmp.clone(), source })?;
    std::fs::rename(&tmp, path).map_err(|source| LearnError::Io { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_tensors_and_metadata_exactly() {
        let dir = std::env::temp_dir().join(format!("evpilot-ckpt-{}", std::process::id()));
        let path = dir.join("a.safetensors");
        let mut c = Checkpoint::default();
        c.put_f32("w", vec![2, 3], vec![1.0, -2.5, 3.25, f32::MIN_POSITIVE, 0.0, 7.0]);
        c.put_f64("mean", vec![0.1, 1.0 / 3.0]);
        c.put_u16("counts", vec![0, 1, 300, u16::MAX]);
        c.metadata.insert("format".into(), "test".into());
        c.save(&path).unwrap();
        let back = Checkpoint::load(&path).unwrap();
        assert_eq!(back, c);
        assert!(!tmp_path(&path).exists());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_same_checkpoint_is_the_same_bytes() {
        let dir = std::env::temp_dir().join(format!("evpilot-ckpt-bytes-{}", std::process::id()));
        let mut c = Checkpoint::default();
        c.put_f32("w", vec![2], vec![1.0, -2.5]);
        c.put_f64("mean", vec![0.5]);
        for k in 0..12 {
            c.metadata.insert(format!("key{k}"), format!("value {k}"));
        }
        let files: Vec<Vec<u8>> = (0..8)
            .map(|i| {
                let path = dir.join(format!("{i}.safetensors"));
                c.save(&path).unwrap();
                assert_eq!(Checkpoint::load(&path).unwrap(), c);
                std::fs::read(&path).unwrap()
            })
            .collect();
        assert!(files.iter().all(|f| *f == files[0]), "the bytes differ between saves");
        let header_len = u64::from_le_bytes(files[0][..8].try_into().unwrap());
        assert_eq!(header_len % 8, 0, "the data must start 8-byte aligned");
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// The file is what the safetensors crate serialises for the same tensors and metadata: the same
    /// header (as JSON; the crate's key order varies) and the same data bytes.
    #[test]
    fn the_file_is_the_crates_serialisation() {
        use safetensors::tensor::TensorView;
        let dir = std::env::temp_dir().join(format!("evpilot-ckpt-crate-{}", std::process::id()));
        let path = dir.join("c.safetensors");
        let mut c = Checkpoint::default();
        c.put_u16("a.counts", (0..70_001).map(|i| (i * 37 % 65_536) as u16).collect());
        c.put_f32("b.w", vec![3, 40_000], (0..120_000).map(|i| i as f32 * -0.25).collect());
        c.put_f64("c.mean", vec![0.1, 1.0 / 3.0, -7.5]);
        c.put_f32("z.bias", vec![1], vec![2.0]);
        c.metadata.insert("format".into(), "test".into());
        c.metadata.insert("round".into(), "3".into());
        c.save(&path).unwrap();
        let ours = std::fs::read(&path).unwrap();

        let bytes: Vec<(String, Dtype, Vec<u8>, Vec<usize>)> = c
            .tensors
            .iter()
            .map(|(k, e)| {
                let (dtype, b) = match &e.data {
                    Data::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                    Data::F64(v) => (Dtype::F64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                    Data::U16(v) => (Dtype::U16, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                };
                (k.clone(), dtype, b, e.shape.clone())
            })
            .collect();
        let views = bytes.iter().map(|(k, d, b, s)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap()));
        let meta = Some(c.metadata.clone().into_iter().collect());
        let crate_file = safetensors::tensor::serialize(views, &meta).unwrap();

        let split = |f: &[u8]| {
            let n = u64::from_le_bytes(f[..8].try_into().unwrap()) as usize;
            let header: serde_json::Value = serde_json::from_slice(&f[8..8 + n]).unwrap();
            (header, f[8 + n..].to_vec())
        };
        let (our_header, our_data) = split(&ours);
        let (crate_header, crate_data) = split(&crate_file);
        assert_eq!(our_header, crate_header);
        assert!(our_data == crate_data, "the data bytes differ from the crate's");
        assert_eq!(ours.len(), crate_file.len());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_shape_that_does_not_match_the_data_is_an_error() {
        let path = std::env::temp_dir().join(format!("evpilot-ckpt-shape-{}.safetensors", std::process::id()));
        let mut c = Checkpoint::default();
        c.put_f32("w", vec![2, 3], vec![1.0; 5]);
        let err = c.save(&path).unwrap_err().to_string();
        assert!(err.contains("`w` has shape [2, 3] but 5 values"), "{err}");
        assert!(!path.exists() && !tmp_path(&path).exists());
    }

    #[test]
    fn garbage_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("evpilot-ckpt-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.safetensors");
        std::fs::write(&path, b"definitely not safetensors").unwrap();
        let err = Checkpoint::load(&path).unwrap_err().to_string();
        assert!(err.contains("bad.safetensors") && err.contains("not a safetensors file"), "{err}");
        let missing = Checkpoint::load(&dir.join("none.safetensors")).unwrap_err().to_string();
        assert!(missing.contains("none.safetensors"), "{missing}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
