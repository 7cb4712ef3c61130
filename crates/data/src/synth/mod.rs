//! `nemosplat synth`: deterministic synthetic underwater sequences with exact ground truth,
//! rendered by our own rasterizer and degraded by the paper's formation model
//! (`nemosplat-medium`), written in the dataset format (docs/DATASET.md).
//!
//! Per frame: the clean radiance `J` (static and dynamic Gaussians, black where there is no
//! surface), the recorded `I_obs = J e^{-beta_D D} + B_inf (1 - e^{-beta_B D})`, the static-only
//! `J` (novel-view ground truth without the moving objects), depth, the dynamic mask (dynamic
//! Gaussians contribute alpha >= 0.5), the water mask (total alpha < 0.5), the class of every
//! dynamic pixel, the medium and the pose; plus a nested `heldout/` sequence at half-frame times
//! between training frames.
//!
//! Depth convention: `D` is the rasterizer's median depth (the camera z of the Gaussian at which
//! the transmittance reaches 1/2: at a silhouette, the surface covering the pixel rather than
//! the expected depth's blend of the two, which lies in empty space) where alpha >= 0.5 and
//! [`WATER_DEPTH`] elsewhere (open water: the formation model then gives `B_inf`). Images, depth
//! and medium therefore obey the formation model exactly, pixel by pixel, as NemoSplat's own
//! renderer assumes (paper, Problem Formulation).
//!
//! Not here: real optics (caustics, lights, sensor noise, blur); the scenes are stylised.

pub mod animals;
pub mod build;
pub mod noise;
pub mod scene;

use crate::error::{DataError, Result};
use crate::format::{
    frame_name, DepthMeta, FrameMeta, Intrinsics, Layer, MaskKind, MediumMeta, Overwrite,
    SequenceMeta, SequenceWriter, HELDOUT_DIR,
};
use crate::poses::Mat4;
use animals::{Animal, Class, FishLook, Orbit};
use build::{add, cross, normalize, scale, sub, Builder, V3};
use nemosplat_medium::{form, restore, transmission_ok, Medium, DEFAULT_T_MIN};
use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::{render, Camera, Gaussians, RenderSettings};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scene::Terrain;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Depth (m) given to open-water pixels: beyond it every preset's water is opaque
/// (`e^{-beta_B * 100} < 1e-3`).
pub const WATER_DEPTH: f32 = 100.0;
/// Metres per step of the 16-bit depth PNGs (1 mm; 65.5 m range).
pub const DEPTH_PNG_METRES: f64 = 0.001;

/// The three synthetic environments (the paper's BoulderShore, Coral, Deepsea).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Sandy shore with boulders, clear coastal water; forward swim; fish schools and a turtle.
    Boulder,
    /// Coral reef in green turbid water; fast orbit (large inter-frame motion); fish and a diver.
    Coral,
    /// Dark deep-sea floor with sponges; panning camera; jellyfish and fish.
    Deepsea,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 3] = [Preset::Boulder, Preset::Coral, Preset::Deepsea];

    /// Lower-case name (command line, folder names).
    pub fn name(self) -> &'static str {
        match self {
            Preset::Boulder => "boulder",
            Preset::Coral => "coral",
            Preset::Deepsea => "deepsea",
        }
    }

    /// The name used in reports (the paper's Table 1).
    pub fn title(self) -> &'static str {
        match self {
            Preset::Boulder => "BoulderShore",
            Preset::Coral => "Coral",
            Preset::Deepsea => "Deepsea",
        }
    }

    /// The water: `(beta_D, beta_B, B_inf)` per metre, R G B; attenuation ordered R > G > B as
    /// Jerlov's water types (and the paper's L_Jerlov) require.
    pub fn water(self) -> ([f32; 3], [f32; 3], [f32; 3]) {
        match self {
            // Clear coastal (Jerlov I-II): blue-green veil, red lost within a few metres.
            Preset::Boulder => ([0.42, 0.11, 0.08], [0.20, 0.16, 0.14], [0.06, 0.32, 0.42]),
            // Green turbid (coastal 3-5): strong backscatter, green veil, short visibility.
            Preset::Coral => ([0.55, 0.30, 0.26], [0.30, 0.34, 0.28], [0.12, 0.42, 0.30]),
            // Deep sea: little backscatter light, near-black blue veil.
            Preset::Deepsea => ([0.36, 0.10, 0.07], [0.12, 0.10, 0.09], [0.01, 0.05, 0.10]),
        }
    }

    /// Dynamic classes present in the preset, in class-index order.
    pub fn classes(self) -> Vec<Class> {
        match self {
            Preset::Boulder => vec![Class::Fish, Class::Turtle],
            Preset::Coral => vec![Class::Fish, Class::Diver],
            Preset::Deepsea => vec![Class::Fish, Class::Jellyfish],
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                DataError::Invalid(format!(
                    "unknown preset {s:?} (expected boulder, coral or deepsea)"
                ))
            })
    }
}

/// What to synthesise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub preset: Preset,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub seed: u64,
    /// Frame rate: timestamps are `i / fps`.
    pub fps: f64,
    /// One held-out view between frames `i` and `i + 1` for every `heldout_every`-th `i`
    /// (0: none).
    pub heldout_every: usize,
}

impl SynthConfig {
    /// The command-line defaults: 48 frames at 320x240, seed 7, 10 fps, held-out every 4.
    pub fn new(preset: Preset) -> Self {
        SynthConfig {
            preset,
            frames: 48,
            width: 320,
            height: 240,
            seed: 7,
            fps: 10.0,
            heldout_every: 4,
        }
    }

    fn validate(&self) -> Result<()> {
        if self.frames == 0 {
            return Err(DataError::Invalid("--frames must be at least 1".into()));
        }
        if self.width < 16 || self.height < 16 || self.width > 8192 || self.height > 8192 {
            return Err(DataError::Invalid(format!(
                "image size {}x{} outside 16..8192",
                self.width, self.height
            )));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(DataError::Invalid(format!("fps {} must be > 0", self.fps)));
        }
        Ok(())
    }

    /// Pinhole intrinsics: 60 degrees of horizontal field of view, centred principal point.
    pub fn intrinsics(&self) -> Intrinsics {
        let f = 0.5 * self.width as f64 / (30f64.to_radians()).tan();
        Intrinsics {
            fx: f,
            fy: f,
            cx: self.width as f64 / 2.0,
            cy: self.height as f64 / 2.0,
        }
    }
}

/// The generated world: static Gaussians, terrain, animals and camera path.
#[derive(Debug)]
pub struct World {
    pub config: SynthConfig,
    pub terrain: Terrain,
    pub static_gaussians: Gaussians<f32>,
    pub animals: Vec<Animal>,
    pub classes: Vec<Class>,
}

/// Everything rendered for one frame time.
#[derive(Clone, Debug)]
pub struct FrameTruth {
    pub frame_time: f64,
    pub cam_from_world: Mat4,
    /// `[H, W, 3]` water-free radiance (static + dynamic).
    pub clean: Vec<f32>,
    /// `[H, W, 3]` static scene only.
    pub clean_static: Vec<f32>,
    /// `[H, W, 3]` what the camera records.
    pub observed: Vec<f32>,
    /// `[H, W]` depth used by the formation model (see the module documentation).
    pub depth: Vec<f32>,
    /// `[H, W]` total alpha.
    pub alpha: Vec<f32>,
    /// `[H, W]` alpha contributed by dynamic Gaussians.
    pub dynamic_alpha: Vec<f32>,
    pub dynamic_mask: Vec<bool>,
    pub water_mask: Vec<bool>,
    /// `[H, W]`: 0 none, `k` = `classes[k - 1]`.
    pub class_map: Vec<u8>,
    pub medium: Medium,
}

impl World {
    /// Builds the world of `config` (deterministic in the seed).
    pub fn new(config: &SynthConfig) -> Result<World> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x4e45_4d4f);
        let (b, terrain) = scene::build(config.preset, config.seed, &mut rng);
        let classes = config.preset.classes();
        let animals = make_animals(config.preset, &mut rng);
        Ok(World {
            config: config.clone(),
            terrain,
            static_gaussians: b.g,
            animals,
            classes,
        })
    }

    /// The dynamic Gaussians at frame time `f` and, per Gaussian, its class index (1-based).
    pub fn dynamic_at(&self, f: f64) -> (Gaussians<f32>, Vec<u8>) {
        let mut b = Builder::default();
        let mut ids = Vec::new();
        for a in &self.animals {
            let before = b.len();
            a.emit(f, &self.terrain, &mut b);
            let k = self
                .classes
                .iter()
                .position(|&c| c == a.class())
                .map_or(0, |k| k + 1) as u8;
            ids.extend(std::iter::repeat_n(k, b.len() - before));
        }
        (b.g, ids)
    }

    /// The veiling light of frame time `f` (a slow 4 % drift, as the camera's depth changes).
    pub fn b_inf(&self, f: f64) -> [f32; 3] {
        let (_, _, b) = self.config.preset.water();
        let s = 1.0 + 0.04 * (std::f64::consts::TAU * f / 40.0).sin();
        [b[0] * s as f32, b[1] * s as f32, b[2] * s as f32]
    }

    /// The medium of frame time `f`.
    pub fn medium(&self, f: f64) -> Medium {
        let (bd, bb, _) = self.config.preset.water();
        Medium::uniform(self.config.width, self.config.height, bd, bb, self.b_inf(f))
    }

    /// `cam_from_world` at frame time `f`.
    pub fn pose(&self, f: f64) -> Mat4 {
        let t = &self.terrain;
        let (eye, target, roll) = match self.config.preset {
            Preset::Boulder => {
                // Forward swim along a 7 m loop, weaving and bobbing, 0.13 m per frame.
                let om = 0.13 / 7.0;
                let th = om * f;
                let r = 7.0 + 0.5 * (0.05 * f).sin();
                let (x, y) = (r * th.cos(), r * th.sin());
                let eye = [x, y, t.height(x, y) + 1.5 + 0.25 * (0.07 * f).sin()];
                let fwd = [-th.sin(), th.cos(), 0.0];
                let side = [th.cos(), th.sin(), 0.0];
                let target = add(
                    add(eye, scale(fwd, 3.0)),
                    add(
                        scale(side, 0.7 * (0.06 * f).sin()),
                        [0.0, 0.0, -1.1 - 0.3 * (0.045 * f).sin()],
                    ),
                );
                (eye, target, 0.03 * (0.04 * f).sin())
            }
            Preset::Coral => {
                // Orbit of the reef, 7.4 degrees per frame: large inter-frame motion.
                let th = 0.13 * f;
                let r = 4.0 + 0.5 * (0.11 * f).sin();
                let (x, y) = (r * th.cos(), r * th.sin());
                let eye = [x, y, t.height(x, y) + 1.8 + 0.5 * (0.09 * f).sin()];
                let target = [0.3 * (0.07 * f).sin(), 0.3 * (0.05 * f).cos(), 0.6];
                (eye, target, 0.05 * (0.08 * f).sin())
            }
            Preset::Deepsea => {
                // Panning survey: slow drift on a 1 m circle, yaw sweeping +-46 degrees.
                let th = 0.02 * f;
                let (x, y) = (th.cos() - 1.0, th.sin());
                let eye = [x, y, t.height(x, y) + 2.0];
                let yaw = 0.8 * (std::f64::consts::TAU * f / 60.0).sin();
                let target = add(eye, [3.0 * yaw.cos(), 3.0 * yaw.sin(), -1.4]);
                (eye, target, 0.0)
            }
        };
        look_at(eye, target, roll)
    }

    /// The camera of frame time `f`.
    pub fn camera(&self, f: f64) -> Camera<f32> {
        Camera::from_parts(
            self.config.width,
            self.config.height,
            self.config.intrinsics().to_array(),
            self.pose(f),
        )
    }

    /// Renders all ground truth of frame time `f`.
    pub fn render_frame(&self, f: f64) -> Result<FrameTruth> {
        let cam = self.camera(f);
        let settings = RenderSettings::default();
        let (dynamic, ids) = self.dynamic_at(f);
        let mut union = self.static_gaussians.clone();
        union.extend(&dynamic)?;
        let full = render(&union, &cam, &settings)?;
        let stat = render(&self.static_gaussians, &cam, &settings)?;
        // Contributions by class: the same Gaussians with one-hot colours (static black), so the
        // composited "colour" of channel k is the alpha that class k contributes at the pixel.
        let n_static = self.static_gaussians.len();
        let mut onehot = union;
        let off = ((0.0 - 0.5) / SH_C0) as f32;
        let on = ((1.0 - 0.5) / SH_C0) as f32;
        for (g, sh) in onehot.sh.chunks_exact_mut(3).enumerate() {
            let k = if g < n_static { 0 } else { ids[g - n_static] };
            for (c, v) in sh.iter_mut().enumerate() {
                *v = if k as usize == c + 1 { on } else { off };
            }
        }
        let contrib = render(&onehot, &cam, &settings)?;
        let n = self.config.width * self.config.height;
        let k = self.classes.len().min(3);
        let mut dynamic_alpha = vec![0f32; n];
        let mut class_map = vec![0u8; n];
        let mut dynamic_mask = vec![false; n];
        for p in 0..n {
            let c = &contrib.rgb[3 * p..3 * p + 3];
            let s: f32 = c[..k].iter().sum();
            dynamic_alpha[p] = s;
            if s >= 0.5 {
                dynamic_mask[p] = true;
                let best = (0..k).max_by(|&a, &b| c[a].total_cmp(&c[b])).unwrap_or(0);
                class_map[p] = best as u8 + 1;
            }
        }
        let water_mask: Vec<bool> = full.alpha.iter().map(|&a| a < 0.5).collect();
        // Median depth: a pixel where two surfaces blend at a silhouette takes the depth of the
        // one that covers it, never a depth between them (where nothing is).
        let depth: Vec<f32> = full
            .depth_median
            .iter()
            .zip(&water_mask)
            .map(|(&d, &w)| if w { WATER_DEPTH } else { d })
            .collect();
        let medium = self.medium(f);
        let observed = form(&full.rgb, &depth, &medium)?;
        Ok(FrameTruth {
            frame_time: f,
            cam_from_world: self.pose(f),
            clean: full.images.rgb,
            clean_static: stat.images.rgb,
            observed,
            depth,
            alpha: full.images.alpha,
            dynamic_alpha,
            dynamic_mask,
            water_mask,
            class_map,
            medium,
        })
    }

    /// Frame times of the training frames.
    pub fn frame_times(&self) -> Vec<f64> {
        (0..self.config.frames).map(|i| i as f64).collect()
    }

    /// Frame times of the held-out views (half-way between training frames).
    pub fn heldout_times(&self) -> Vec<f64> {
        let every = self.config.heldout_every;
        if every == 0 {
            return Vec::new();
        }
        (0..self.config.frames.saturating_sub(1))
            .step_by(every)
            .map(|i| i as f64 + 0.5)
            .collect()
    }
}

/// `cam_from_world` of a camera at `eye` looking at `target` (world z up), rolled by `roll`.
pub fn look_at(eye: V3, target: V3, roll: f64) -> Mat4 {
    let z = normalize(sub(target, eye));
    let x0 = normalize(cross(z, [0.0, 0.0, 1.0]));
    let y0 = cross(z, x0);
    let (s, c) = roll.sin_cos();
    let x = add(scale(x0, c), scale(y0, s));
    let y = cross(z, x);
    // Rows of cam_from_world's rotation are the camera axes in the world.
    let rows = [x, y, z];
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = rows[i][j];
        }
        m[i][3] = -(rows[i][0] * eye[0] + rows[i][1] * eye[1] + rows[i][2] * eye[2]);
    }
    m[3][3] = 1.0;
    m
}

fn school(rng: &mut ChaCha8Rng, path: Orbit, look: FishLook, count: usize, spread: V3) -> Animal {
    let offsets = (0..count)
        .map(|_| {
            [
                rng.gen_range(-1.0..1.0) * spread[0],
                rng.gen_range(-1.0..1.0) * spread[1],
                rng.gen_range(-1.0..1.0) * spread[2],
            ]
        })
        .collect();
    let phases = (0..count)
        .map(|_| rng.gen_range(0.0..std::f64::consts::TAU))
        .collect();
    Animal::School {
        path,
        look,
        offsets,
        phases,
    }
}

fn orbit(centre: [f64; 2], theta0: f64, omega: f64, r0: f64, z0: f64, phase: f64) -> Orbit {
    Orbit {
        centre,
        theta0,
        omega,
        r0,
        ra: 0.0,
        rf: 0.0,
        z0,
        za: 0.0,
        zf: 0.0,
        phase,
    }
}

fn make_animals(preset: Preset, rng: &mut ChaCha8Rng) -> Vec<Animal> {
    let mut out = Vec::new();
    match preset {
        Preset::Boulder => {
            // Schools and the turtle keep pace with the camera's loop (omega = 0.13 / 7), a few
            // metres ahead, weaving across its path so they cross the view.
            let om = 0.13 / 7.0;
            let silver = FishLook {
                length: 0.28,
                back: [0.35, 0.42, 0.48],
                belly: [0.85, 0.87, 0.88],
                stripe: None,
            };
            let yellow = FishLook {
                length: 0.2,
                back: [0.85, 0.70, 0.15],
                belly: [0.95, 0.90, 0.55],
                stripe: Some([0.15, 0.15, 0.2]),
            };
            let mut p1 = orbit([0.0, 0.0], 0.55, om * 1.1, 7.0, 1.0, 0.3);
            (p1.ra, p1.rf, p1.za, p1.zf) = (1.2, 0.045, 0.3, 0.05);
            out.push(school(rng, p1, silver, 14, [0.5, 0.6, 0.3]));
            let mut p2 = orbit([0.0, 0.0], 0.35, om * 0.8, 6.6, 0.7, 1.9);
            (p2.ra, p2.rf, p2.za, p2.zf) = (0.9, 0.06, 0.2, 0.04);
            out.push(school(rng, p2, yellow, 9, [0.35, 0.35, 0.2]));
            let mut pt = orbit([0.0, 0.0], 0.45, om * 0.9, 7.6, 0.9, 0.0);
            (pt.ra, pt.rf, pt.za, pt.zf) = (1.0, 0.035, 0.25, 0.03);
            out.push(Animal::Turtle {
                path: pt,
                size: 0.7,
            });
        }
        Preset::Coral => {
            let looks = [
                FishLook {
                    length: 0.14,
                    back: [0.95, 0.45, 0.10],
                    belly: [0.98, 0.70, 0.40],
                    stripe: Some([0.95, 0.95, 0.95]),
                },
                FishLook {
                    length: 0.12,
                    back: [0.20, 0.35, 0.85],
                    belly: [0.45, 0.65, 0.95],
                    stripe: None,
                },
                FishLook {
                    length: 0.2,
                    back: [0.90, 0.85, 0.20],
                    belly: [0.95, 0.92, 0.60],
                    stripe: Some([0.1, 0.1, 0.1]),
                },
            ];
            for (k, look) in looks.into_iter().enumerate() {
                let mut p = orbit(
                    [0.0, 0.0],
                    k as f64 * 2.1,
                    -0.05 - 0.02 * k as f64,
                    1.7 + 0.5 * k as f64,
                    0.9 + 0.3 * k as f64,
                    k as f64,
                );
                (p.ra, p.rf, p.za, p.zf) = (0.4, 0.07, 0.25, 0.06);
                out.push(school(rng, p, look, 10, [0.3, 0.3, 0.2]));
            }
            let mut pd = orbit([0.0, 0.0], 1.0, 0.035, 2.8, 1.5, 0.5);
            (pd.ra, pd.rf, pd.za, pd.zf) = (0.3, 0.05, 0.2, 0.04);
            out.push(Animal::Diver { path: pd });
        }
        Preset::Deepsea => {
            for k in 0..6 {
                let th = -0.9 + 0.36 * k as f64;
                let mut p = orbit(
                    [-1.0, 0.0],
                    th,
                    0.004 * if k % 2 == 0 { 1.0 } else { -1.0 },
                    rng.gen_range(2.5..4.5),
                    rng.gen_range(1.0..2.4),
                    k as f64,
                );
                (p.ra, p.rf, p.za, p.zf) = (0.2, 0.03, 0.15, 0.05);
                out.push(Animal::Jellyfish {
                    path: p,
                    radius: rng.gen_range(0.12..0.22),
                    phase: rng.gen_range(0.0..6.0),
                });
            }
            let dark = FishLook {
                length: 0.45,
                back: [0.30, 0.26, 0.28],
                belly: [0.55, 0.50, 0.50],
                stripe: None,
            };
            let mut p = orbit([-1.0, 0.0], -0.6, 0.03, 3.5, 0.8, 0.2);
            (p.ra, p.rf, p.za, p.zf) = (0.6, 0.04, 0.3, 0.05);
            out.push(school(rng, p, dark, 5, [0.6, 0.6, 0.3]));
        }
    }
    out
}

/// Wall time of the phases of [`synthesise`] and checks of its output.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SynthReport {
    pub preset: String,
    pub frames: usize,
    pub heldout: usize,
    pub static_gaussians: usize,
    pub build_s: f64,
    pub render_s: f64,
    pub write_s: f64,
    pub total_s: f64,
    /// Restoring the frames with the true depth and medium against the clean `J`, on pixels
    /// whose transmission is above the clamp in every channel, from the 8-bit files and from the
    /// float images before quantisation: (sum of squared errors, values), what
    /// `nemosplat_eval::image::psnr_of_se` turns into a PSNR (this crate computes no metric).
    pub restore_se_8bit: (f64, usize),
    pub restore_se_float: (f64, usize),
    /// Share of pixels scored by the restoration check.
    pub restore_coverage: f64,
    /// Mean share of dynamic and of water pixels.
    pub dynamic_fraction: f64,
    pub water_fraction: f64,
}

/// Accumulates restoration squared errors.
#[derive(Default)]
struct RestoreAcc {
    se8: f64,
    sef: f64,
    n: usize,
    total: usize,
}

impl RestoreAcc {
    fn add(&mut self, t: &FrameTruth) -> Result<()> {
        let ok = transmission_ok(&t.depth, &t.medium, DEFAULT_T_MIN)?;
        let q = |v: &[f32]| -> Vec<f32> {
            v.iter()
                .map(|&x| crate::io::quantize_u8(x) as f32 / 255.0)
                .collect()
        };
        let (obs8, clean8) = (q(&t.observed), q(&t.clean));
        let r8 = restore(&obs8, &t.depth, &t.medium, DEFAULT_T_MIN)?;
        let rf = restore(&t.observed, &t.depth, &t.medium, DEFAULT_T_MIN)?;
        for (p, &good) in ok.iter().enumerate() {
            self.total += 1;
            if !good {
                continue;
            }
            self.n += 1;
            for c in 0..3 {
                let i = 3 * p + c;
                self.se8 += ((r8[i].clamp(0.0, 1.0) - clean8[i]) as f64).powi(2);
                self.sef += ((rf[i] - t.clean[i]) as f64).powi(2);
            }
        }
        Ok(())
    }
}

fn write_truth(w: &SequenceWriter, name: &str, t: &FrameTruth) -> Result<()> {
    w.write_rgb(Layer::Images, name, &t.observed)?;
    w.write_rgb(Layer::Clean, name, &t.clean)?;
    w.write_rgb(Layer::Static, name, &t.clean_static)?;
    w.write_depth(name, &t.depth, Some(&t.water_mask))?;
    w.write_mask(MaskKind::Dynamic, name, &t.dynamic_mask)?;
    w.write_mask(MaskKind::Water, name, &t.water_mask)?;
    w.write_dynamic_alpha(name, &t.dynamic_alpha)?;
    w.write_class_map(name, &t.class_map)
}

/// Renders and writes the sequence of `config` to `out` (all-or-nothing), calling `progress`
/// after every rendered view with `(done, total)`.
pub fn synthesise(
    config: &SynthConfig,
    out: &Path,
    overwrite: Overwrite,
    mut progress: impl FnMut(usize, usize),
) -> Result<SynthReport> {
    let t0 = Instant::now();
    let world = World::new(config)?;
    let t_build = t0.elapsed().as_secs_f64();
    let (bd, bb, _) = config.preset.water();
    let name = format!("{}-s{}", config.preset.name(), config.seed);
    let mut meta = SequenceMeta::new(
        &name,
        config.width,
        config.height,
        config.fps,
        config.intrinsics(),
    );
    meta.depth = Some(DepthMeta {
        png_metres_per_unit: DEPTH_PNG_METRES,
        water_depth: Some(WATER_DEPTH as f64),
        units: "metres".into(),
    });
    meta.medium = Some(MediumMeta {
        beta_d: bd,
        beta_b: bb,
        t_min: DEFAULT_T_MIN,
        units: "1/m".into(),
    });
    meta.classes = world.classes.iter().map(|c| c.name().to_string()).collect();
    meta.provenance = serde_json::json!({
        "generator": "nemosplat synth",
        "version": env!("CARGO_PKG_VERSION"),
        "preset": config.preset.name(),
        "seed": config.seed,
        "frames": config.frames,
        "heldout_every": config.heldout_every,
        "static_gaussians": world.static_gaussians.len(),
    });
    let mut held_meta = meta.clone();
    held_meta.name = format!("{name}-heldout");
    let mut writer = SequenceWriter::create(out, meta, overwrite)?;
    let held_times = world.heldout_times();
    let total = config.frames + held_times.len();
    let mut acc = RestoreAcc::default();
    let (mut render_s, mut write_s) = (0.0, 0.0);
    let (mut dyn_frac, mut water_frac) = (0.0, 0.0);
    let n_px = (config.width * config.height) as f64;
    let mut done = 0;
    let mut one = |w: &mut SequenceWriter, i: usize, f: f64, score: bool| -> Result<()> {
        let tr = Instant::now();
        let t = world.render_frame(f)?;
        render_s += tr.elapsed().as_secs_f64();
        let tw = Instant::now();
        let name = frame_name(i);
        write_truth(w, &name, &t)?;
        w.push_frame(
            FrameMeta {
                name,
                stamp: f / config.fps,
                b_inf: Some(t.medium.b_inf),
                intrinsics: None,
            },
            t.cam_from_world,
        );
        write_s += tw.elapsed().as_secs_f64();
        if score {
            acc.add(&t)?;
            dyn_frac += t.dynamic_mask.iter().filter(|&&m| m).count() as f64 / n_px;
            water_frac += t.water_mask.iter().filter(|&&m| m).count() as f64 / n_px;
        }
        done += 1;
        progress(done, total);
        Ok(())
    };
    for (i, f) in world.frame_times().into_iter().enumerate() {
        one(&mut writer, i, f, true)?;
    }
    if !held_times.is_empty() {
        let mut held = writer.nested(HELDOUT_DIR, held_meta)?;
        for (i, &f) in held_times.iter().enumerate() {
            one(&mut held, i, f, false)?;
        }
        held.finish()?;
    }
    let tw = Instant::now();
    writer.finish()?;
    write_s += tw.elapsed().as_secs_f64();
    let frames = config.frames as f64;
    Ok(SynthReport {
        preset: config.preset.name().into(),
        frames: config.frames,
        heldout: held_times.len(),
        static_gaussians: world.static_gaussians.len(),
        build_s: t_build,
        render_s,
        write_s,
        total_s: t0.elapsed().as_secs_f64(),
        restore_se_8bit: (acc.se8, 3 * acc.n),
        restore_se_float: (acc.sef, 3 * acc.n),
        restore_coverage: acc.n as f64 / acc.total.max(1) as f64,
        dynamic_fraction: dyn_frac / frames,
        water_fraction: water_frac / frames,
    })
}
