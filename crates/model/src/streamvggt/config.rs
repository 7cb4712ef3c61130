//! Named configurations of the geometry estimator (paper, Geometry Estimator; StreamVGGT).
//!
//! - `tiny`: the parity-fixture size (`shared/fixtures/streamvggt/README.md`).
//! - `small`: what we can train on 2 CPU cores: a 4-block, 192-wide DINOv2-style tokenizer and a
//!   6-layer, 192-wide alternating aggregator (3 heads of 64, so attention stays matmul-bound),
//!   a 64-feature DPT head, on 224-pixel-wide inputs (16 x 12 patches): 12.8 M parameters and
//!   0.3 s per frame forward on this machine, about 1/110 of `full` (`nemosplat bench model`),
//!   which a 2-hour training budget can move. The width matches ViT-Ti so a distilled DINOv2
//!   tokenizer could be dropped in.
//! - `full`: StreamVGGT (DINOv2 ViT-L/14 with 4 registers, width 1024, 24 alternating layers,
//!   16 heads), loading the public checkpoint.

use serde::{Deserialize, Serialize};

/// The DINOv2 tokenizer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TokenizerConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub num_register_tokens: usize,
}

/// The camera head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraHeadConfig {
    pub trunk_depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub iterations: usize,
}

/// The DPT depth head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DptConfig {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
    pub head_features_2: usize,
}

/// The whole geometry estimator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeometryConfig {
    pub name: String,
    /// Image size the position embedding was trained for (square, multiple of the patch).
    pub img_size: usize,
    pub patch_size: usize,
    /// Width images are resized to by the preprocessing.
    pub input_width: usize,
    pub tokenizer: TokenizerConfig,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub num_register_tokens: usize,
    pub rope_freq: f64,
    pub camera: CameraHeadConfig,
    pub dpt: DptConfig,
}

impl GeometryConfig {
    /// Looks a preset up by name.
    pub fn preset(name: &str) -> Option<GeometryConfig> {
        match name {
            "tiny" => Some(Self::tiny()),
            "small" => Some(Self::small()),
            "full" => Some(Self::full()),
            _ => None,
        }
    }

    /// The fixture configuration.
    pub fn tiny() -> Self {
        GeometryConfig {
            name: "tiny".into(),
            img_size: 518,
            patch_size: 14,
            input_width: 98,
            tokenizer: TokenizerConfig {
                embed_dim: 64,
                depth: 2,
                num_heads: 4,
                mlp_ratio: 4.0,
                num_register_tokens: 4,
            },
            embed_dim: 64,
            depth: 2,
            num_heads: 4,
            mlp_ratio: 4.0,
            num_register_tokens: 4,
            rope_freq: 100.0,
            camera: CameraHeadConfig {
                trunk_depth: 2,
                num_heads: 4,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 16,
                out_channels: [8, 16, 32, 32],
                layer_idx: [0, 1, 1, 1],
                head_features_2: 32,
            },
        }
    }

    /// The configuration trained on this project's CPUs (see the module docs).
    pub fn small() -> Self {
        GeometryConfig {
            name: "small".into(),
            img_size: 224,
            patch_size: 14,
            input_width: 224,
            tokenizer: TokenizerConfig {
                embed_dim: 192,
                depth: 4,
                num_heads: 3,
                mlp_ratio: 4.0,
                num_register_tokens: 4,
            },
            embed_dim: 192,
            depth: 6,
            num_heads: 3,
            mlp_ratio: 4.0,
            num_register_tokens: 4,
            rope_freq: 100.0,
            camera: CameraHeadConfig {
                trunk_depth: 2,
                num_heads: 3,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 64,
                out_channels: [48, 96, 192, 192],
                layer_idx: [1, 3, 4, 5],
                head_features_2: 32,
            },
        }
    }

    /// StreamVGGT.
    pub fn full() -> Self {
        GeometryConfig {
            name: "full".into(),
            img_size: 518,
            patch_size: 14,
            input_width: 518,
            tokenizer: TokenizerConfig {
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                mlp_ratio: 4.0,
                num_register_tokens: 4,
            },
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_ratio: 4.0,
            num_register_tokens: 4,
            rope_freq: 100.0,
            camera: CameraHeadConfig {
                trunk_depth: 4,
                num_heads: 16,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 256,
                out_channels: [256, 512, 1024, 1024],
                layer_idx: [4, 11, 17, 23],
                head_features_2: 32,
            },
        }
    }

    /// Tokens per frame before the patches: camera + registers.
    pub fn patch_start(&self) -> usize {
        1 + self.num_register_tokens
    }
}
