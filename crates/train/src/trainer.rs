//! The training run: stages in order, AdamW with warm-up and cosine decay per stage, gradient
//! clipping, checkpoints (parameters, adapters and optimiser moments in one safetensors file,
//! the position in `checkpoint.json`) from which a killed run resumes exactly, a JSONL loss log,
//! a loss-curve PNG, and the exported model (LoRA merged into the backbone, f16 or f32) that
//! `nemosplat reconstruct --model` loads.

use crate::clips::{draw, ClipConfig, TrainSequence};
use crate::losses::LossWeights;
use crate::objective::{clip_loss, teacher_targets, Objective, Stage};
use crate::optim::{learning_rate, AdamW, AdamWConfig};
use crate::params::{merge_adapters, ParamStore, Trainable};
use crate::{Result, TrainError};
use candle_core::{DType, Device, Tensor, Var};
use nemosplat_model::checkpoint::{Checkpoint, RandomInit, Source};
use nemosplat_model::lora::{adapted_keys, attach, attach_vars, LoraConfig};
use nemosplat_model::net::{NemoSplatConfig, NemoSplatNet, WaterModel};
use nemosplat_model::text::TextEncoder;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

/// One stage of the schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StagePlan {
    pub stage: Stage,
    pub steps: usize,
    /// Peak learning rate of this stage (default: `[optim] lr`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// Loss weights of this stage (default: the run's `[losses]`); a table given here replaces
    /// the run's whole table, its missing keys taking the defaults of [`LossWeights`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub losses: Option<LossWeights>,
}

impl StagePlan {
    /// A stage with the run's learning rate and loss weights.
    pub fn new(stage: Stage, steps: usize) -> Self {
        StagePlan {
            stage,
            steps,
            lr: None,
            losses: None,
        }
    }
}

/// Precision of the exported model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExportDtype {
    F16,
    F32,
}

/// Everything a run needs besides its data (the TOML of `configs/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Network configuration: `tiny`, `small` or `full`.
    pub model: String,
    /// Initial weights (a NemoSplat or StreamVGGT safetensors; keys it lacks start random).
    pub init: Option<PathBuf>,
    /// A StreamVGGT checkpoint whose predictions are the pose and depth targets (else the
    /// dataset's).
    pub teacher: Option<PathBuf>,
    pub seed: u64,
    pub stages: Vec<StagePlan>,
    pub optim: AdamWConfig,
    pub clips: ClipConfig,
    pub losses: LossWeights,
    pub lora: LoraConfig,
    /// Steps between checkpoints (and at every stage end).
    pub checkpoint_every: usize,
    /// The text of class 0 for `L_sem`.
    pub background_text: String,
    /// LPIPS (AlexNet) in `L_phys-render`.
    pub lpips: bool,
    /// `W_bound = 1 + lambda exp(-d / (sigma_frac min(H, W)))`.
    pub boundary_lambda: f32,
    pub boundary_sigma_frac: f32,
    pub export_dtype: ExportDtype,
    /// `physical` (the paper) or `baked` (the "w/o media head" ablation: no media head,
    /// `L_phys-render` compares the raw frame with the Gaussians' render itself, no water terms).
    pub water: WaterModel,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: "small".into(),
            init: None,
            teacher: None,
            seed: 0,
            stages: vec![
                StagePlan::new(Stage::Geometry, 400),
                StagePlan::new(Stage::Disentangler, 200),
                StagePlan::new(Stage::Full, 200),
            ],
            optim: AdamWConfig::default(),
            clips: ClipConfig::default(),
            losses: LossWeights::default(),
            lora: LoraConfig::default(),
            checkpoint_every: 50,
            background_text: "the seabed, rocks and open water".into(),
            lpips: true,
            boundary_lambda: 2.0,
            boundary_sigma_frac: 0.1,
            export_dtype: ExportDtype::F16,
            water: WaterModel::Physical,
        }
    }
}

/// One logged step (a line of `log.jsonl`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: u64,
    pub stage: Stage,
    pub lr: f64,
    pub grad_norm: f64,
    pub seconds: f64,
    pub clip: String,
    pub terms: BTreeMap<String, f64>,
}

/// Where a run stands (`checkpoint.json`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Position {
    /// Steps done over all stages.
    pub global_step: u64,
    pub stage_index: usize,
    pub step_in_stage: usize,
    pub adam_t: u64,
    /// The tensors file of this position (`checkpoint-STEP.safetensors`, beside the json): the
    /// json is written after it and names it, so a run killed at any moment leaves a pair that
    /// belongs together. Runs from before it kept `checkpoint.safetensors`.
    #[serde(default)]
    pub tensors: Option<String>,
}

/// Largest LoRA rank a configuration may ask for (the `full` model's narrowest adapted width
/// is 1024; a rank near it is no longer low-rank).
pub const MAX_LORA_RANK: usize = 256;
/// Longest clip and largest stride, in frames (a clip of L frames holds L renders and their
/// gradients at once).
pub const MAX_CLIP_FRAMES: usize = 64;
/// Most steps a schedule may hold in all.
pub const MAX_STEPS: usize = 100_000_000;

impl TrainConfig {
    /// Refuses a configuration whose sizes would allocate without bound (a rank, clip length or
    /// stride read from a file may be anything) or that cannot run, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: String| {
            Err(TrainError::Invalid(format!(
                "training configuration: {what}"
            )))
        };
        let total: usize = self
            .stages
            .iter()
            .map(|s| s.steps)
            .fold(0, usize::saturating_add);
        if total == 0 {
            return Err(TrainError::Invalid("the schedule has no step".into()));
        }
        if total > MAX_STEPS {
            return bad(format!("{total} steps in all (at most {MAX_STEPS})"));
        }
        if self.lora.rank == 0 || self.lora.rank > MAX_LORA_RANK {
            return bad(format!(
                "lora.rank {} (1 to {MAX_LORA_RANK})",
                self.lora.rank
            ));
        }
        for (name, v) in [
            ("clips.lengths", &self.clips.lengths),
            ("clips.strides", &self.clips.strides),
        ] {
            if v.is_empty() || v.iter().any(|&x| x == 0 || x > MAX_CLIP_FRAMES) {
                return bad(format!(
                    "{name} {v:?} (each 1 to {MAX_CLIP_FRAMES}, at least one)"
                ));
            }
        }
        if !(self.optim.lr.is_finite() && self.optim.lr > 0.0) {
            return bad(format!("optim.lr {} (a positive number)", self.optim.lr));
        }
        Ok(())
    }
}

/// How a run ended.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub seconds: f64,
    pub trainable_parameters: usize,
    pub model: PathBuf,
    pub model_bytes: u64,
    pub final_terms: BTreeMap<String, f64>,
}

/// Finds the sequences under each path (a sequence folder, or a folder of them), sorted.
pub fn find_sequences(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if nemosplat_data::Sequence::is_sequence(p) {
            out.push(p.clone());
            continue;
        }
        let rd = std::fs::read_dir(p).map_err(|e| {
            TrainError::Invalid(format!("{}: cannot list training data: {e}", p.display()))
        })?;
        let mut found: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|q| nemosplat_data::Sequence::is_sequence(q))
            .collect();
        if found.is_empty() {
            return Err(TrainError::Invalid(format!(
                "{}: neither a sequence nor a folder of sequences (no sequence.json)",
                p.display()
            )));
        }
        found.sort();
        out.extend(found);
    }
    Ok(out)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    nemosplat_data::io::write_atomic(path, bytes).map_err(|e| TrainError::Invalid(e.to_string()))
}

fn save_tensors(path: &Path, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
    let tmp = path.with_extension("safetensors.partial");
    let m: HashMap<String, Tensor> = tensors.clone().into_iter().collect();
    candle_core::safetensors::save(&m, &tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        TrainError::Invalid(format!("{}: cannot rename into place: {e}", path.display()))
    })?;
    Ok(())
}

/// A source that takes keys from a checkpoint when it has them and draws the rest at random.
struct InitSource {
    file: Option<Checkpoint>,
    random: RandomInit,
}

impl Source for InitSource {
    fn get(&self, key: &str, shape: &[usize]) -> nemosplat_model::Result<Tensor> {
        if let Some(f) = &self.file {
            if let Ok(t) = f.get(key, shape) {
                return Ok(t);
            }
        }
        self.random.get(key, shape)
    }
}

/// The training run.
pub struct Trainer {
    pub config: TrainConfig,
    pub net_config: NemoSplatConfig,
    pub out: PathBuf,
    seqs: Vec<TrainSequence>,
    class_text: Tensor,
    w_bound: Tensor,
    lpips: Option<nemosplat_eval::lpips::Lpips>,
    teacher: Option<nemosplat_model::GeometryNet>,
    pub store: ParamStore,
    adam: AdamW,
    pub position: Position,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Trainer({:?}, {:?})", self.out, self.position)
    }
}

impl Trainer {
    /// Prepares a run writing into `out`: loads the data at the model's input size, encodes the
    /// class names, builds the parameters; with `resume`, continues from `out`'s checkpoint.
    pub fn new(
        config: TrainConfig,
        data: &[PathBuf],
        out: &Path,
        text: &dyn TextEncoder,
        resume: bool,
    ) -> Result<Self> {
        config.validate()?;
        let mut net_config = NemoSplatConfig::preset(&config.model).ok_or_else(|| {
            TrainError::Invalid(format!(
                "unknown model configuration {:?} (tiny, small, full)",
                config.model
            ))
        })?;
        net_config.water = config.water;
        let g = &net_config.geometry;
        let roots = find_sequences(data)?;
        // Global class ids: 1 + index in the sorted union of the sequences' class names.
        let mut names: Vec<String> = Vec::new();
        for r in &roots {
            let s = nemosplat_data::Sequence::open(r)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
            for c in &s.meta.classes {
                if !names.contains(c) {
                    names.push(c.clone());
                }
            }
        }
        names.sort();
        let id = |n: &str| {
            names
                .iter()
                .position(|m| m == n)
                .map_or(0, |i| i as u32 + 1)
        };
        let seqs = roots
            .iter()
            .map(|r| TrainSequence::load(r, g.input_width, g.patch_size, &id))
            .collect::<Result<Vec<_>>>()?;
        let e = net_config.disentangler.embed_dim;
        if text.dim() != e {
            return Err(TrainError::Invalid(format!(
                "the text encoder embeds in {} dimensions, the disentangler in {e}",
                text.dim()
            )));
        }
        let mut tv = Vec::with_capacity((names.len() + 1) * e);
        tv.extend(text.encode(&config.background_text)?);
        for n in &names {
            tv.extend(text.encode(n)?);
        }
        let class_text = Tensor::from_vec(tv, (names.len() + 1, e), &Device::Cpu)?;
        let (h, w) = seqs[0].size;
        if let Some(s) = seqs.iter().find(|s| s.size != (h, w)) {
            return Err(TrainError::Invalid(format!(
                "{}: input size {:?} differs from the first sequence's {:?} (train on one frame size)",
                s.root.display(),
                s.size,
                (h, w)
            )));
        }
        let wb = nemosplat_model::heads::disentangler::boundary_weight(
            h,
            w,
            config.boundary_lambda,
            config.boundary_sigma_frac,
        );
        let w_bound = Tensor::from_vec(wb, (h, w), &Device::Cpu)?;
        let lpips = if config.lpips {
            let dir = nemosplat_eval::lpips::default_weights_dir();
            Some(nemosplat_eval::lpips::Lpips::load(
                nemosplat_eval::lpips::LpipsNet::Alex,
                &dir,
            )?)
        } else {
            None
        };
        let teacher = match &config.teacher {
            Some(p) => {
                let ck = Checkpoint::from_safetensors(p, DType::F32, &Device::Cpu)?;
                Some(nemosplat_model::GeometryNet::from_checkpoint(&ck, g)?)
            }
            None => None,
        };
        let init = InitSource {
            file: match &config.init {
                Some(p) => Some(Checkpoint::from_safetensors(p, DType::F32, &Device::Cpu)?),
                None => None,
            },
            random: RandomInit {
                seed: config.seed,
                dtype: DType::F32,
                device: Device::Cpu,
            },
        };
        let first = Trainable {
            prefixes: config.stages[0].stage.trainable_prefixes(),
        };
        let nc = net_config.clone();
        let store = ParamStore::collect(&init, &first, |src| {
            NemoSplatNet::from_source(src, &nc).map(|_| ())
        })?;
        std::fs::create_dir_all(out).map_err(|e| {
            TrainError::Invalid(format!(
                "{}: cannot create the run folder: {e}",
                out.display()
            ))
        })?;
        let mut tr = Trainer {
            adam: AdamW::new(config.optim),
            config,
            net_config,
            out: out.to_path_buf(),
            seqs,
            class_text,
            w_bound,
            lpips,
            teacher,
            store,
            position: Position {
                global_step: 0,
                stage_index: 0,
                step_in_stage: 0,
                adam_t: 0,
                tensors: None,
            },
        };
        let ck = out.join("checkpoint.json");
        if resume && ck.is_file() {
            tr.resume()?;
        } else if ck.is_file() {
            return Err(TrainError::Invalid(format!(
                "{} holds a run already: resume it or choose another folder",
                out.display()
            )));
        } else {
            // A fresh run starts a fresh log.
            write_atomic(&out.join("log.jsonl"), b"")?;
            let cfg = serde_json::to_vec_pretty(&tr.config)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
            write_atomic(&out.join("config.json"), &cfg)?;
        }
        Ok(tr)
    }

    /// Sequences loaded for training.
    pub fn sequences(&self) -> usize {
        self.seqs.len()
    }

    /// Total steps of the schedule.
    pub fn total_steps(&self) -> u64 {
        self.config.stages.iter().map(|s| s.steps as u64).sum()
    }

    fn stage(&self) -> Option<&StagePlan> {
        self.config.stages.get(self.position.stage_index)
    }

    /// Makes the store match the current stage (trainable split, adapters).
    fn enter_stage(&mut self) -> Result<()> {
        let Some(plan) = self.stage().cloned() else {
            return Ok(());
        };
        let store = std::mem::take(&mut self.store);
        self.store = store.restage(&Trainable {
            prefixes: plan.stage.trainable_prefixes(),
        })?;
        if plan.stage.uses_lora() && self.store.lora.is_empty() {
            let mut net = NemoSplatNet::from_source(&self.store.source(), &self.net_config)?;
            let vars = attach(&mut net.geometry.aggregator, &self.config.lora)?;
            let keys = adapted_keys(
                net.geometry.aggregator.frame_blocks.len(),
                &self.config.lora,
            )?;
            if vars.len() != 2 * keys.len() {
                return Err(TrainError::Invalid(
                    "LoRA adapters and keys disagree".into(),
                ));
            }
            for (k, ab) in keys.iter().zip(vars.chunks(2)) {
                self.store.lora.insert(format!("lora.{k}.a"), ab[0].clone());
                self.store.lora.insert(format!("lora.{k}.b"), ab[1].clone());
            }
        }
        self.settle_adapters()
    }

    /// Outside a LoRA stage the adapters of an earlier one are merged into the backbone
    /// (`W + (alpha / r) B A`, then frozen or trained as the stage says) and dropped: a later
    /// disentangler stage must see the adapted backbone without training the adapters, and a
    /// later LoRA stage starts fresh ones, as the paper's stage 2 does.
    fn settle_adapters(&mut self) -> Result<()> {
        let uses = self.stage().is_some_and(|p| p.stage.uses_lora());
        if uses || self.store.lora.is_empty() {
            return Ok(());
        }
        let keys = adapted_keys(self.net_config.geometry.depth, &self.config.lora)?;
        self.store.merge_lora(&keys, self.config.lora.scale())
    }

    /// The network of the current parameters (adapters attached in a LoRA stage).
    pub fn network(&self) -> Result<NemoSplatNet> {
        let mut net = NemoSplatNet::from_source(&self.store.source(), &self.net_config)?;
        if !self.store.lora.is_empty() {
            let keys = adapted_keys(
                net.geometry.aggregator.frame_blocks.len(),
                &self.config.lora,
            )?;
            let pairs = keys
                .iter()
                .map(|k| {
                    let a = self.store.lora.get(&format!("lora.{k}.a"));
                    let b = self.store.lora.get(&format!("lora.{k}.b"));
                    match (a, b) {
                        (Some(a), Some(b)) => Ok((a.clone(), b.clone())),
                        _ => Err(TrainError::Invalid(format!("no LoRA adapter for `{k}`"))),
                    }
                })
                .collect::<Result<Vec<(Var, Var)>>>()?;
            attach_vars(&mut net.geometry.aggregator, &self.config.lora, &pairs)?;
        }
        Ok(net)
    }

    /// Moves to the stage of the next step (entering it); None when the schedule is done.
    fn current_plan(&mut self) -> Result<Option<StagePlan>> {
        while let Some(plan) = self.stage() {
            if self.position.step_in_stage < plan.steps {
                break;
            }
            self.position.stage_index += 1;
            self.position.step_in_stage = 0;
            self.adam = AdamW::new(self.config.optim);
            self.enter_stage()?;
        }
        let Some(plan) = self.stage().cloned() else {
            return Ok(None);
        };
        if self.position.step_in_stage == 0 && self.position.stage_index == 0 {
            self.enter_stage()?;
        }
        Ok(Some(plan))
    }

    /// The loss of the next step's clip and its gradients, without updating anything.
    fn loss_and_grads(
        &mut self,
        plan: &StagePlan,
    ) -> Result<(
        crate::objective::StepLoss,
        candle_core::backprop::GradStore,
        String,
    )> {
        let clip = draw(
            &self.seqs,
            &self.config.clips,
            self.config.seed,
            self.position.global_step,
        )?;
        let net = self.network()?;
        let teacher = match &self.teacher {
            Some(t) => Some(teacher_targets(t, &clip)?),
            None => None,
        };
        let obj = Objective {
            weights: plan.losses.unwrap_or(self.config.losses),
            class_text: &self.class_text,
            w_bound: &self.w_bound,
            lpips: self.lpips.as_ref(),
            t_min: f64::from(nemosplat_medium::DEFAULT_T_MIN),
        };
        let loss = clip_loss(&net, &clip, plan.stage, &obj, teacher.as_ref())?;
        let grads = loss.total.backward()?;
        Ok((loss, grads, clip.source))
    }

    /// Gradient L2 norm of every parameter for the next step's clip (None: no gradient reached
    /// it), without updating anything: which tensors a stage trains, seen from the graph.
    pub fn probe_gradients(&mut self) -> Result<BTreeMap<String, Option<f64>>> {
        let Some(plan) = self.current_plan()? else {
            return Err(TrainError::Invalid("the schedule is done".into()));
        };
        let (_, grads, _) = self.loss_and_grads(&plan)?;
        let mut out = BTreeMap::new();
        for (k, v) in self.store.vars() {
            let g = match grads.get(v.as_tensor()) {
                Some(g) => Some(f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?).sqrt()),
                None => None,
            };
            out.insert(k.to_string(), g);
        }
        for (k, t) in &self.store.frozen {
            let g = match grads.get(t) {
                Some(g) => Some(f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?).sqrt()),
                None => None,
            };
            out.insert(format!("frozen:{k}"), g);
        }
        Ok(out)
    }

    /// One step; returns its record, or None when the schedule is done.
    pub fn step(&mut self) -> Result<Option<StepRecord>> {
        let Some(plan) = self.current_plan()? else {
            return Ok(None);
        };
        let t0 = std::time::Instant::now();
        let (loss, grads, source) = self.loss_and_grads(&plan)?;
        let optim = AdamWConfig {
            lr: plan.lr.unwrap_or(self.config.optim.lr),
            ..self.config.optim
        };
        let lr = learning_rate(&optim, self.position.step_in_stage, plan.steps);
        let vars = self.store.vars();
        let info = self.adam.step(&vars, &grads, lr)?;
        let rec = StepRecord {
            step: self.position.global_step,
            stage: plan.stage,
            lr,
            grad_norm: info.grad_norm,
            seconds: t0.elapsed().as_secs_f64(),
            clip: source,
            terms: loss.terms,
        };
        self.position.global_step += 1;
        self.position.step_in_stage += 1;
        self.position.adam_t = self.adam.t;
        let mut line =
            serde_json::to_string(&rec).map_err(|e| TrainError::Invalid(e.to_string()))?;
        line.push('\n');
        let log = self.out.join("log.jsonl");
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&log)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", log.display())))?;
        f.write_all(line.as_bytes())
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", log.display())))?;
        let stage_end = self.position.step_in_stage == plan.steps;
        if stage_end
            || (self.config.checkpoint_every > 0
                && self
                    .position
                    .global_step
                    .is_multiple_of(self.config.checkpoint_every as u64))
        {
            self.checkpoint()?;
        }
        Ok(Some(rec))
    }

    /// Writes `checkpoint-STEP.safetensors` (parameters, adapters, optimiser moments), then
    /// `checkpoint.json` (where the run stands, naming that file), each atomically, and only
    /// then removes the previous tensors file: `kill -9` at any point leaves a consistent pair.
    pub fn checkpoint(&mut self) -> Result<()> {
        let mut t = self.store.tensors();
        t.extend(self.adam.state_tensors());
        let name = format!("checkpoint-{:08}.safetensors", self.position.global_step);
        save_tensors(&self.out.join(&name), &t)?;
        let previous = self.position.tensors.replace(name.clone());
        let j = serde_json::to_vec_pretty(&self.position)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        write_atomic(&self.out.join("checkpoint.json"), &j)?;
        for old in previous
            .into_iter()
            .chain(["checkpoint.safetensors".to_string()])
        {
            if old != name {
                let _ = std::fs::remove_file(self.out.join(old));
            }
        }
        Ok(())
    }

    fn resume(&mut self) -> Result<()> {
        let jp = self.out.join("checkpoint.json");
        let text = std::fs::read_to_string(&jp)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", jp.display())))?;
        let pos: Position = serde_json::from_str(&text)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", jp.display())))?;
        if pos.stage_index > self.config.stages.len() {
            return Err(TrainError::Invalid(format!(
                "{}: stage {} but the schedule has {}",
                jp.display(),
                pos.stage_index,
                self.config.stages.len()
            )));
        }
        self.position = pos.clone();
        self.enter_stage()?;
        let tp = self
            .out
            .join(pos.tensors.as_deref().unwrap_or("checkpoint.safetensors"));
        if pos.tensors.as_deref().is_some_and(|t| {
            t.contains(['/', '\\']) || !t.starts_with("checkpoint-") || !t.ends_with(".safetensors")
        }) {
            return Err(TrainError::Invalid(format!(
                "{}: tensors file {:?} is not a checkpoint-STEP.safetensors beside it",
                jp.display(),
                pos.tensors
            )));
        }
        self.store.load_values(&tp)?;
        self.settle_adapters()?;
        let file = candle_core::safetensors::load(&tp, &Device::Cpu).map_err(|e| {
            TrainError::Invalid(format!("{}: cannot read safetensors: {e}", tp.display()))
        })?;
        self.adam.load_state(&file, pos.adam_t);
        // The log keeps exactly the steps the checkpoint has done.
        let log = self.out.join("log.jsonl");
        let kept: String = std::fs::read_to_string(&log)
            .unwrap_or_default()
            .lines()
            .filter(|l| {
                serde_json::from_str::<StepRecord>(l).is_ok_and(|r| r.step < pos.global_step)
            })
            .map(|l| format!("{l}\n"))
            .collect();
        write_atomic(&log, kept.as_bytes())?;
        tracing::info!(step = pos.global_step, "resumed");
        Ok(())
    }

    /// Writes the model `reconstruct` loads: every network tensor with the LoRA updates merged
    /// into the backbone weights (`W + (alpha / r) B A`), in the configured precision, plus
    /// `model.json` (the network configuration).
    pub fn export(&self, path: &Path) -> Result<u64> {
        let mut t: BTreeMap<String, Tensor> = self
            .store
            .tensors()
            .into_iter()
            .filter(|(k, _)| !k.starts_with("lora."))
            .collect();
        let keys = adapted_keys(self.net_config.geometry.depth, &self.config.lora)?;
        merge_adapters(&mut t, &self.store.lora, &keys, self.config.lora.scale())?;
        let dt = match self.config.export_dtype {
            ExportDtype::F16 => DType::F16,
            ExportDtype::F32 => DType::F32,
        };
        let t = t
            .into_iter()
            .map(|(k, v)| Ok((k, v.detach().to_dtype(dt)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        save_tensors(path, &t)?;
        let cfg = serde_json::to_vec_pretty(&self.net_config)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        write_atomic(&path.with_extension("json"), &cfg)?;
        Ok(std::fs::metadata(path).map(|m| m.len()).unwrap_or(0))
    }
}

/// The loss-curve PNG of a run's log (total and every term, log scale).
pub fn loss_curve(log: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(log)
        .map_err(|e| TrainError::Invalid(format!("{}: {e}", log.display())))?;
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for l in text.lines() {
        let r: StepRecord = serde_json::from_str(l)
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", log.display())))?;
        for (k, v) in r.terms {
            series.entry(k).or_default().push((r.step as f64, v));
        }
    }
    let palette: [[u8; 3]; 14] = [
        [20, 20, 20],
        [220, 70, 30],
        [30, 120, 200],
        [40, 160, 60],
        [150, 60, 180],
        [200, 150, 20],
        [0, 160, 160],
        [200, 40, 120],
        [120, 120, 120],
        [100, 60, 20],
        [120, 170, 255],
        [160, 200, 60],
        [255, 120, 170],
        [60, 60, 140],
    ];
    // Total first, then the terms; a running mean of 10 steps keeps the curves readable.
    let mut names: Vec<String> = series.keys().cloned().collect();
    names.sort_by_key(|n| (n != "total", n.clone()));
    let s: Vec<nemosplat_eval::plot::Series> = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let pts = &series[n];
            let sm: Vec<(f64, f64)> = (0..pts.len())
                .map(|j| {
                    let lo = j.saturating_sub(9);
                    let m = pts[lo..=j].iter().map(|p| p.1).sum::<f64>() / (j - lo + 1) as f64;
                    (pts[j].0, m)
                })
                .collect();
            (n.clone(), sm, palette[i % palette.len()])
        })
        .collect();
    let cv = nemosplat_eval::plot::plot_curves(&s, "TRAINING LOSSES", "STEP", 1.5, 900, 520);
    let png_bytes = nemosplat_data::io::encode_rgb8_png(&cv.rgb, cv.width, cv.height)
        .map_err(|e| TrainError::Invalid(e.to_string()))?;
    write_atomic(png, &png_bytes)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    /// Sizes from a configuration file are checked before anything is built from them.
    #[test]
    fn oversized_configurations_are_refused_naming_the_field(
    ) -> std::result::Result<(), Box<dyn std::error::Error>> {
        let ok = TrainConfig::default();
        ok.validate()?;
        type Edit = fn(&mut TrainConfig);
        let cases: [(&str, Edit); 5] = [
            ("lora.rank", |c| c.lora.rank = 1_000_000_000),
            ("lora.rank", |c| c.lora.rank = 0),
            ("clips.lengths", |c| c.clips.lengths = vec![2, 100_000]),
            ("clips.strides", |c| c.clips.strides = vec![]),
            ("steps in all", |c| c.stages[0].steps = usize::MAX),
        ];
        for (field, edit) in cases {
            let mut c = TrainConfig::default();
            edit(&mut c);
            let e = c.validate().expect_err(field).to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        Ok(())
    }
}
