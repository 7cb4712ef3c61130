//! The parameters being trained: every tensor of the network by its checkpoint key, each either
//! a trainable [`Var`] or a frozen constant, plus the LoRA adapters of stage 2. The network is
//! rebuilt from the store before each step ([`ParamStore::source`]), because the model
//! pre-transposes its linear weights into new tensors that an in-place update would not reach.

use crate::{Result, TrainError};
use candle_core::{DType, Device, Tensor, Var};
use nemosplat_model::checkpoint::Source;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::Path;

/// Which parameters a stage trains, by key prefix.
#[derive(Clone, Debug, PartialEq)]
pub struct Trainable {
    /// Keys starting with one of these are trained; every other key is frozen.
    pub prefixes: Vec<String>,
}

impl Trainable {
    /// Whether `key` is trained.
    pub fn contains(&self, key: &str) -> bool {
        self.prefixes.iter().any(|p| key.starts_with(p.as_str()))
    }
}

/// Every parameter by key.
#[derive(Debug, Default)]
pub struct ParamStore {
    pub trainable: BTreeMap<String, Var>,
    pub frozen: BTreeMap<String, Tensor>,
    /// LoRA adapters `lora.<layer key>.{a,b}` (stage 2), trained, applied on top of the frozen
    /// backbone; merged into the backbone's weights when the model is exported.
    pub lora: BTreeMap<String, Var>,
}

/// A [`Source`] that records the keys a network asks for and takes each from `init`.
struct Recording<'a> {
    init: &'a dyn Source,
    seen: RefCell<BTreeMap<String, Tensor>>,
}

impl Source for Recording<'_> {
    fn get(&self, key: &str, shape: &[usize]) -> nemosplat_model::Result<Tensor> {
        let t = self.init.get(key, shape)?;
        self.seen.borrow_mut().insert(key.to_string(), t.clone());
        Ok(t)
    }
}

/// The store as a checkpoint source (current values; Var tensors keep their graph identity so
/// the gradients of a step land on them).
struct StoreSource<'a>(&'a ParamStore);

impl Source for StoreSource<'_> {
    fn get(&self, key: &str, shape: &[usize]) -> nemosplat_model::Result<Tensor> {
        let t = match (self.0.trainable.get(key), self.0.frozen.get(key)) {
            (Some(v), _) => v.as_tensor().clone(),
            (None, Some(t)) => t.clone(),
            (None, None) => {
                return Err(nemosplat_model::ModelError::Invalid(format!(
                    "parameter `{key}` is not in the training store"
                )))
            }
        };
        if t.dims() != shape {
            return Err(nemosplat_model::ModelError::Invalid(format!(
                "parameter `{key}` has shape {:?}, the network wants {shape:?}",
                t.dims()
            )));
        }
        Ok(t)
    }
}

impl ParamStore {
    /// Collects the parameters `build` asks for from `init`, splitting them by `trainable`.
    pub fn collect(
        init: &dyn Source,
        trainable: &Trainable,
        build: impl FnOnce(&dyn Source) -> nemosplat_model::Result<()>,
    ) -> Result<Self> {
        let rec = Recording {
            init,
            seen: RefCell::new(BTreeMap::new()),
        };
        build(&rec).map_err(|e| TrainError::Invalid(format!("building the network: {e}")))?;
        let mut store = ParamStore::default();
        for (k, t) in rec.seen.into_inner() {
            let t = t.to_dtype(DType::F32)?.contiguous()?;
            if trainable.contains(&k) {
                store.trainable.insert(k, Var::from_tensor(&t)?);
            } else {
                store.frozen.insert(k, t);
            }
        }
        Ok(store)
    }

    /// The current parameters as a source for building the network.
    pub fn source(&self) -> impl Source + '_ {
        StoreSource(self)
    }

    /// Every trained variable (network parameters, then adapters), in key order.
    pub fn vars(&self) -> Vec<(&str, &Var)> {
        self.trainable
            .iter()
            .chain(self.lora.iter())
            .map(|(k, v)| (k.as_str(), v))
            .collect()
    }

    /// Number of trained scalars.
    pub fn trainable_count(&self) -> usize {
        self.vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// All tensors by key (trained and frozen; adapters under `lora.`).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        let mut m: BTreeMap<String, Tensor> = self.frozen.clone();
        for (k, v) in self.trainable.iter().chain(self.lora.iter()) {
            m.insert(k.clone(), v.as_tensor().clone());
        }
        m
    }

    /// Re-splits the parameters for another stage (values kept; adapters kept).
    pub fn restage(self, trainable: &Trainable) -> Result<Self> {
        let mut out = ParamStore {
            lora: self.lora,
            ..Default::default()
        };
        let all = self.frozen.into_iter().chain(
            self.trainable
                .into_iter()
                .map(|(k, v)| (k, v.as_tensor().detach())),
        );
        for (k, t) in all {
            if trainable.contains(&k) {
                out.trainable.insert(k, Var::from_tensor(&t)?);
            } else {
                out.frozen.insert(k, t.detach());
            }
        }
        Ok(out)
    }

    /// Loads the values of `path` (a training checkpoint or exported model) into this store:
    /// every key of the store must be there with its shape; adapters are created for every
    /// `lora.` key of the file.
    pub fn load_values(&mut self, path: &Path) -> Result<()> {
        let file = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| {
            TrainError::Invalid(format!("{}: cannot read safetensors: {e}", path.display()))
        })?;
        let get = |k: &str, want: &[usize]| -> Result<Tensor> {
            let t = file.get(k).ok_or_else(|| {
                TrainError::Invalid(format!("{}: missing key `{k}`", path.display()))
            })?;
            if t.dims() != want {
                return Err(TrainError::Invalid(format!(
                    "{}: key `{k}` has shape {:?}, expected {want:?}",
                    path.display(),
                    t.dims()
                )));
            }
            Ok(t.to_dtype(DType::F32)?)
        };
        for (k, v) in self.trainable.iter() {
            v.set(&get(k, v.dims())?)?;
        }
        let keys: Vec<String> = self.frozen.keys().cloned().collect();
        for k in keys {
            let dims = self.frozen[&k].dims().to_vec();
            let t = get(&k, &dims)?;
            self.frozen.insert(k, t);
        }
        for (k, t) in file.iter().filter(|(k, _)| k.starts_with("lora.")) {
            let t = t.to_dtype(DType::F32)?;
            match self.lora.get(k) {
                Some(v) => v.set(&t)?,
                None => {
                    self.lora.insert(k.clone(), Var::from_tensor(&t)?);
                }
            }
        }
        Ok(())
    }

    /// Merges the adapters into the weights they adapt (trained or frozen, values only) and
    /// drops them. `keys`: the adapted layers (`lora.<key>.{a,b}` on `<key>.weight`).
    pub fn merge_lora(&mut self, keys: &[String], scale: f64) -> Result<()> {
        let mut weights = BTreeMap::new();
        for k in keys {
            let wk = format!("{k}.weight");
            if let Some(t) = self.trainable.get(&wk).map(|v| v.as_tensor().detach()) {
                weights.insert(wk, t);
            } else if let Some(t) = self.frozen.get(&wk) {
                weights.insert(wk, t.clone());
            }
        }
        merge_adapters(&mut weights, &self.lora, keys, scale)?;
        for (wk, t) in weights {
            match self.trainable.get(&wk) {
                Some(v) => v.set(&t)?,
                None => {
                    self.frozen.insert(wk, t.detach());
                }
            }
        }
        self.lora.clear();
        Ok(())
    }
}

/// `W <- W + scale B A` in `tensors` for every adapted layer `key` whose adapters
/// `lora.<key>.{a,b}` are in `lora`; an adapter on a weight `tensors` lacks is an error.
pub fn merge_adapters(
    tensors: &mut BTreeMap<String, Tensor>,
    lora: &BTreeMap<String, Var>,
    keys: &[String],
    scale: f64,
) -> Result<()> {
    for k in keys {
        let (Some(a), Some(b)) = (
            lora.get(&format!("lora.{k}.a")),
            lora.get(&format!("lora.{k}.b")),
        ) else {
            continue;
        };
        let wk = format!("{k}.weight");
        let w = tensors
            .get(&wk)
            .ok_or_else(|| TrainError::Invalid(format!("LoRA on `{k}` but no weight `{wk}`")))?;
        let delta = (b.as_tensor().matmul(a.as_tensor())? * scale)?;
        let merged = (w + delta)?.detach();
        tensors.insert(wk, merged);
    }
    Ok(())
}
