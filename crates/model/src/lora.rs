//! LoRA adapters (Hu et al. 2021) on the backbone's attention and MLP linears, as the paper's
//! stage 2 trains it ("the visual backbone is frozen and LoRA is applied"): `y = W x + b +
//! (alpha / r) B A x` with `A: [r, in]` drawn from a seeded uniform (Kaiming, as `peft`) and
//! `B: [out, r] = 0`, so an attached adapter starts as the identity change.

use crate::nn::block::Block;
use crate::nn::ops::Lora;
use crate::streamvggt::aggregator::Aggregator;
use crate::Result;
use candle_core::{Tensor, Var};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Which linears of a block get an adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoraTarget {
    Qkv,
    Proj,
    Fc1,
    Fc2,
}

/// Where and how big.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f64,
    pub targets: Vec<LoraTarget>,
    /// Aggregator layers (frame and global block of each); `None`: all.
    pub layers: Option<Vec<usize>>,
    pub seed: u64,
}

impl LoraConfig {
    /// The update's scale `alpha / r`.
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank.max(1) as f64
    }
}

impl Default for LoraConfig {
    /// Rank 8, alpha 16, every attention and MLP linear of every layer.
    fn default() -> Self {
        LoraConfig {
            rank: 8,
            alpha: 16.0,
            targets: vec![
                LoraTarget::Qkv,
                LoraTarget::Proj,
                LoraTarget::Fc1,
                LoraTarget::Fc2,
            ],
            layers: None,
            seed: 0,
        }
    }
}

fn adapter(
    l: &mut crate::nn::ops::Linear,
    cfg: &LoraConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<Var> {
    let (input, output) = l.dims()?;
    let dev = l.wt.device().clone();
    // kaiming_uniform_(a = sqrt(5)): bound = sqrt(6 / ((1 + 5) fan_in)).
    let bound = 1.0 / (input as f64).sqrt();
    let a: Vec<f32> = (0..cfg.rank * input)
        .map(|_| rng.gen_range(-bound..bound) as f32)
        .collect();
    let a =
        Var::from_tensor(&Tensor::from_vec(a, (cfg.rank, input), &dev)?.to_dtype(l.wt.dtype())?)?;
    let b = Var::zeros((output, cfg.rank), l.wt.dtype(), &dev)?;
    l.lora = Some(Lora {
        a: a.clone(),
        b: b.clone(),
        scale: cfg.scale(),
    });
    Ok(b)
}

/// The linear of `b` that `t` names.
fn target_linear(b: &mut Block, t: LoraTarget) -> &mut crate::nn::ops::Linear {
    match t {
        LoraTarget::Qkv => &mut b.attn.qkv,
        LoraTarget::Proj => &mut b.attn.proj,
        LoraTarget::Fc1 => &mut b.mlp.fc1,
        LoraTarget::Fc2 => &mut b.mlp.fc2,
    }
}

fn attach_block(
    b: &mut Block,
    cfg: &LoraConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
    out: &mut Vec<Var>,
) -> Result<()> {
    for &t in &cfg.targets {
        let l = target_linear(b, t);
        let bvar = adapter(l, cfg, rng)?;
        if let Some(lo) = &l.lora {
            out.push(lo.a.clone());
        }
        out.push(bvar);
    }
    Ok(())
}

/// Attaches adapters to the aggregator's blocks; returns the adapter variables (A and B), the
/// only tensors to train in stage 2.
pub fn attach(agg: &mut Aggregator, cfg: &LoraConfig) -> Result<Vec<Var>> {
    if cfg.rank == 0 {
        return Err(crate::ModelError::Invalid(
            "LoRA rank must be at least 1".into(),
        ));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut vars = Vec::new();
    let depth = agg.frame_blocks.len();
    let layers: Vec<usize> = cfg.layers.clone().unwrap_or_else(|| (0..depth).collect());
    for &i in &layers {
        if i >= depth {
            return Err(crate::ModelError::Invalid(format!(
                "LoRA layer {i} >= depth {depth}"
            )));
        }
        attach_block(&mut agg.frame_blocks[i], cfg, &mut rng, &mut vars)?;
        attach_block(&mut agg.global_blocks[i], cfg, &mut rng, &mut vars)?;
    }
    Ok(vars)
}

/// The checkpoint key of each adapted linear (`aggregator.frame_blocks.3.attn.qkv`), in the
/// order [`attach`] creates adapters: per layer the frame block then the global block, per block
/// the targets in `cfg` order.
pub fn adapted_keys(depth: usize, cfg: &LoraConfig) -> Result<Vec<String>> {
    let layers: Vec<usize> = cfg.layers.clone().unwrap_or_else(|| (0..depth).collect());
    let mut keys = Vec::new();
    for &i in &layers {
        if i >= depth {
            return Err(crate::ModelError::Invalid(format!(
                "LoRA layer {i} >= depth {depth}"
            )));
        }
        for kind in ["frame_blocks", "global_blocks"] {
            for t in &cfg.targets {
                let name = match t {
                    LoraTarget::Qkv => "attn.qkv",
                    LoraTarget::Proj => "attn.proj",
                    LoraTarget::Fc1 => "mlp.fc1",
                    LoraTarget::Fc2 => "mlp.fc2",
                };
                keys.push(format!("aggregator.{kind}.{i}.{name}"));
            }
        }
    }
    Ok(keys)
}

/// Attaches existing adapter variables (`a: [r, in]`, `b: [out, r]`, one pair per key of
/// [`adapted_keys`], in that order) to a freshly built aggregator: how a trainer that rebuilds
/// the network each step keeps training the same adapters.
pub fn attach_vars(agg: &mut Aggregator, cfg: &LoraConfig, pairs: &[(Var, Var)]) -> Result<()> {
    let depth = agg.frame_blocks.len();
    let layers: Vec<usize> = cfg.layers.clone().unwrap_or_else(|| (0..depth).collect());
    let mut it = pairs.iter();
    let scale = cfg.scale();
    for &i in &layers {
        for blk in [&mut agg.frame_blocks[i], &mut agg.global_blocks[i]] {
            for &t in &cfg.targets {
                let l = target_linear(blk, t);
                let (a, b) = it.next().ok_or_else(|| {
                    crate::ModelError::Invalid("fewer LoRA adapters than adapted linears".into())
                })?;
                let (input, output) = l.dims()?;
                if a.dims() != [cfg.rank, input] || b.dims() != [output, cfg.rank] {
                    return Err(crate::ModelError::Invalid(format!(
                        "LoRA adapter of layer {i} is {:?} x {:?}, expected [{}, {input}] x [{output}, {}]",
                        a.dims(),
                        b.dims(),
                        cfg.rank,
                        cfg.rank
                    )));
                }
                l.lora = Some(Lora {
                    a: a.clone(),
                    b: b.clone(),
                    scale,
                });
            }
        }
    }
    if it.next().is_some() {
        return Err(crate::ModelError::Invalid(
            "more LoRA adapters than adapted linears".into(),
        ));
    }
    Ok(())
}

/// Detaches every backbone parameter (tokenizer and aggregator) from the graph: they receive no
/// gradient (the frozen backbone of stage 2). Adapters are untouched.
pub fn freeze_backbone(agg: &mut Aggregator) {
    let mut ts: Vec<&mut Tensor> = vec![&mut agg.camera_token, &mut agg.register_token];
    for b in agg
        .frame_blocks
        .iter_mut()
        .chain(agg.global_blocks.iter_mut())
    {
        ts.extend(b.tensors_mut());
    }
    let tk = &mut agg.tokenizer;
    ts.extend([
        &mut tk.patch_weight,
        &mut tk.patch_bias,
        &mut tk.cls_token,
        &mut tk.pos_embed,
        &mut tk.register_tokens,
        &mut tk.mask_token,
    ]);
    for b in tk.blocks.iter_mut() {
        ts.extend(b.tensors_mut());
    }
    ts.extend(tk.norm.tensors_mut());
    for t in ts {
        *t = t.detach();
    }
}
