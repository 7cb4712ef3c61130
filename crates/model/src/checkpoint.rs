//! Loading weights by key path (`vb.pp("aggregator").pp("frame_blocks").pp(i)`), exactly the
//! StreamVGGT / PyTorch state-dict names, so a checkpoint that does not fit fails at load naming
//! the key: a missing key, a wrong shape, and (in [`Checkpoint::finish`]) any unexpected key.
//! f16 and bf16 tensors are converted to the model's dtype.

use crate::{ModelError, Result};
use candle_core::{DType, Device, Tensor};
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

/// Where parameters come from.
pub trait Source {
    /// The tensor `key` with exactly `shape`, in the model dtype.
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor>;
}

/// The tensors of a checkpoint, with a record of which keys were taken.
#[derive(Debug)]
pub struct Checkpoint {
    pub path: String,
    tensors: HashMap<String, Tensor>,
    used: RefCell<BTreeSet<String>>,
    dtype: DType,
}

/// The most a `.safetensors.gz` checkpoint may expand (weights compress by far less).
pub const MAX_GZIP_RATIO: u64 = 64;

impl Checkpoint {
    /// Reads a safetensors file (f32, f16 or bf16 tensors).
    /// A name ending in `.gz` is a gzip-compressed safetensors file (the shipped model: f16
    /// weights compress by about a tenth), decompressed in memory.
    pub fn from_safetensors(path: &Path, dtype: DType, dev: &Device) -> Result<Self> {
        let fail = |msg: String| ModelError::Checkpoint {
            path: path.display().to_string(),
            msg,
        };
        let tensors = if path.extension().is_some_and(|e| e == "gz") {
            use std::io::Read;
            let file = std::fs::File::open(path).map_err(|e| fail(format!("cannot open: {e}")))?;
            // Bounded by the compressed size: weights compress by little (f16 by about a
            // tenth), a gzip bomb by up to 1032:1; stop reading past the bound instead of
            // filling the memory.
            let compressed = file
                .metadata()
                .map_err(|e| fail(format!("cannot open: {e}")))?
                .len();
            let limit = compressed.saturating_mul(MAX_GZIP_RATIO).max(1 << 20);
            let mut bytes = Vec::new();
            flate2::read::GzDecoder::new(std::io::BufReader::new(file))
                .take(limit + 1)
                .read_to_end(&mut bytes)
                .map_err(|e| fail(format!("not a readable gzip file: {e}")))?;
            if bytes.len() as u64 > limit {
                return Err(fail(format!(
                    "decompresses to more than {MAX_GZIP_RATIO} times its {compressed} bytes: not a compressed checkpoint"
                )));
            }
            candle_core::safetensors::load_buffer(&bytes, dev)
                .map_err(|e| fail(format!("cannot read safetensors: {e}")))?
        } else {
            candle_core::safetensors::load(path, dev)
                .map_err(|e| fail(format!("cannot read safetensors: {e}")))?
        };
        Ok(Self::from_tensors(
            &path.display().to_string(),
            tensors,
            dtype,
        ))
    }

    /// The configuration file beside a checkpoint: `model.json` for `model.safetensors` or
    /// `model.safetensors.gz`.
    pub fn config_beside(path: &Path) -> std::path::PathBuf {
        let base = if path.extension().is_some_and(|e| e == "gz") {
            path.with_extension("")
        } else {
            path.to_path_buf()
        };
        base.with_extension("json")
    }

    /// Wraps tensors already in memory (`name` is used in errors).
    pub fn from_tensors(name: &str, tensors: HashMap<String, Tensor>, dtype: DType) -> Self {
        Checkpoint {
            path: name.to_string(),
            tensors,
            used: RefCell::new(BTreeSet::new()),
            dtype,
        }
    }

    /// Keeps only the keys under `prefix.`, with the prefix removed (e.g. `weights.` in the
    /// fixtures).
    pub fn strip_prefix(mut self, prefix: &str) -> Self {
        let p = format!("{prefix}.");
        self.tensors = self
            .tensors
            .into_iter()
            .filter_map(|(k, v)| k.strip_prefix(&p).map(|s| (s.to_string(), v)))
            .collect();
        self
    }

    /// Fails naming every key that was neither used nor under one of `ignored` prefixes
    /// (e.g. `point_head.`, `track_head.`).
    pub fn finish(&self, ignored: &[&str]) -> Result<()> {
        let used = self.used.borrow();
        let mut extra: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| !used.contains(*k) && !ignored.iter().any(|p| k.starts_with(p)))
            .collect();
        extra.sort();
        if extra.is_empty() {
            return Ok(());
        }
        let shown: Vec<&str> = extra.iter().take(8).map(|s| s.as_str()).collect();
        Err(ModelError::Checkpoint {
            path: self.path.clone(),
            msg: format!(
                "{} unexpected key(s) for this configuration: {}{}",
                extra.len(),
                shown.join(", "),
                if extra.len() > 8 { ", ..." } else { "" }
            ),
        })
    }
}

impl Source for Checkpoint {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self
            .tensors
            .get(key)
            .ok_or_else(|| ModelError::Checkpoint {
                path: self.path.clone(),
                msg: format!("missing key `{key}` (expected shape {shape:?})"),
            })?;
        if t.dims() != shape {
            return Err(ModelError::Checkpoint {
                path: self.path.clone(),
                msg: format!("key `{key}` has shape {:?}, expected {shape:?}", t.dims()),
            });
        }
        self.used.borrow_mut().insert(key.to_string());
        Ok(t.to_dtype(self.dtype)?)
    }
}

/// A source that records the requested keys and shapes and hands out stride-0 zeros (no memory),
/// to list a configuration's parameters without allocating them.
#[derive(Debug, Default)]
pub struct ShapeRecorder {
    pub keys: RefCell<BTreeMap<String, Vec<usize>>>,
}

impl Source for ShapeRecorder {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        self.keys
            .borrow_mut()
            .insert(key.to_string(), shape.to_vec());
        Ok(Tensor::zeros((), DType::F32, &Device::Cpu)?.broadcast_as(shape)?)
    }
}

/// A source that hands out what `inner` gives and keeps a copy of every tensor by its key, so
/// the weights a network was built from can be written out (`nemosplat bench model --export`
/// gives the PyTorch twin of `scripts/bench_pytorch/` the same random weights).
pub struct Recording<'a> {
    pub inner: &'a dyn Source,
    pub tensors: RefCell<BTreeMap<String, Tensor>>,
}

impl std::fmt::Debug for Recording<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Recording({} tensors)", self.tensors.borrow().len())
    }
}

impl<'a> Recording<'a> {
    pub fn new(inner: &'a dyn Source) -> Self {
        Recording {
            inner,
            tensors: RefCell::new(BTreeMap::new()),
        }
    }
}

impl Source for Recording<'_> {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self.inner.get(key, shape)?;
        self.tensors.borrow_mut().insert(key.to_string(), t.clone());
        Ok(t)
    }
}

/// A key path into a [`Source`].
#[derive(Clone)]
pub struct Vb<'a> {
    src: &'a dyn Source,
    prefix: String,
}

impl std::fmt::Debug for Vb<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Vb({:?})", self.prefix)
    }
}

impl<'a> Vb<'a> {
    /// The root of any source.
    pub fn new(src: &'a dyn Source) -> Self {
        Vb {
            src,
            prefix: String::new(),
        }
    }

    /// The sub-path `name` (a module name or an index).
    pub fn pp(&self, name: impl std::fmt::Display) -> Vb<'a> {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Vb {
            src: self.src,
            prefix,
        }
    }

    /// The full key of `name` under this path.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The tensor `name` with exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.src.get(&self.key(name), shape)
    }
}

/// Random weights for benchmarks and tests without a checkpoint: deterministic per key and seed;
/// matrices uniform with variance `1 / fan_in`, norms 1, biases 0, LayerScale 0.1, tokens small.
#[derive(Debug)]
pub struct RandomInit {
    pub seed: u64,
    pub dtype: DType,
    pub device: Device,
}

impl Source for RandomInit {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let n: usize = shape.iter().product();
        let h = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x1000_0000_01b3)
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ h);
        let last = key.rsplit('.').next().unwrap_or("");
        let v: Vec<f32> = if shape.len() == 1 && last == "weight" {
            vec![1.0; n]
        } else if shape.len() == 1 && last == "bias" {
            vec![0.0; n]
        } else if last == "gamma" {
            vec![0.1; n]
        } else if shape.len() >= 2 && (last == "weight") {
            let fan_in: usize = shape[1..].iter().product();
            let a = (3.0 / fan_in.max(1) as f32).sqrt();
            (0..n).map(|_| rng.gen_range(-a..a)).collect()
        } else {
            (0..n).map(|_| rng.gen_range(-0.05f32..0.05)).collect()
        };
        Ok(Tensor::from_vec(v, shape, &self.device)?.to_dtype(self.dtype)?)
    }
}

/// Reads the tensors of a PyTorch checkpoint (`torch.save` zip, read by candle's unpickler; no
/// Python needed). The state dict may be the top-level object or under `model` / `state_dict`;
/// a DistributedDataParallel `module.` prefix is removed.
pub fn read_pth(path: &Path) -> Result<HashMap<String, Tensor>> {
    let err = |msg: String| ModelError::Checkpoint {
        path: path.display().to_string(),
        msg,
    };
    let mut last = String::from("no tensors found");
    for key in [None, Some("model"), Some("state_dict")] {
        match read_all_caught(path, key) {
            Ok(v) if !v.is_empty() => {
                return Ok(v
                    .into_iter()
                    .map(|(k, t)| {
                        (
                            k.strip_prefix("module.").map(str::to_string).unwrap_or(k),
                            t,
                        )
                    })
                    .collect());
            }
            Ok(_) => {}
            Err(e) => last = e.to_string(),
        }
    }
    Err(err(format!("cannot read a PyTorch state dict: {last}")))
}

/// candle's unpickler on `path`, with its panics turned into errors: on some corrupt pickles
/// (a tensor rebuilt from a tuple too short) it indexes past a vector (found by
/// `crates/cli/tests/fuzz.rs`). The panic hook is silenced for the call so the user sees one
/// error line, not a panic message.
fn read_all_caught(
    path: &Path,
    key: Option<&str>,
) -> std::result::Result<Vec<(String, Tensor)>, String> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let r = std::panic::catch_unwind(|| candle_core::pickle::read_all_with_key(path, key));
    std::panic::set_hook(hook);
    match r {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("the pickle is corrupt (candle's unpickler failed on it)".into()),
    }
}

/// Parameters from several sources by key prefix: a key under `prefix` is looked up in the
/// source as `source_prefix` + the rest (e.g. NemoSplat's `gaussian_param_head.` in an AnySplat
/// checkpoint's `encoder.gaussian_param_head.`). The first matching rule wins; a final rule with
/// an empty prefix catches the rest.
pub struct Composite<'a> {
    pub rules: Vec<(String, String, &'a dyn Source)>,
}

impl std::fmt::Debug for Composite<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r: Vec<(&str, &str)> = self
            .rules
            .iter()
            .map(|(a, b, _)| (a.as_str(), b.as_str()))
            .collect();
        write!(f, "Composite({r:?})")
    }
}

impl Source for Composite<'_> {
    fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        for (prefix, src_prefix, src) in &self.rules {
            if let Some(rest) = key.strip_prefix(prefix.as_str()) {
                return src.get(&format!("{src_prefix}{rest}"), shape);
            }
        }
        Err(ModelError::Invalid(format!("no source for key `{key}`")))
    }
}
