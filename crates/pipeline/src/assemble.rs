//! The scene assembler (paper, Problem Formulation: `G_static ∪ G_dyn,i`): what the network
//! reconstruction, the oracle and the test-time refinement share between "a frame's Gaussians
//! are known" and "the 4D scene exists". Frames are pushed one at a time: their static
//! Gaussians as raw AnySplat channels with a log-confidence, pooled and voxel-fused in passes
//! (`nemosplat_scene::voxel`; the log-sum-exp confidences carry over, so memory follows the
//! scene, not the video length), their dynamic Gaussians as the frame's own set, their camera
//! as a [`SceneFrame`]. [`SceneAssembler::finish`] fuses what is left and activates the static
//! set as AnySplat activates its fused logits.

use crate::Result;
use nemosplat_scene::gaussian::GaussianSet;
use nemosplat_scene::scene4d::{Composite, Scene4D, SceneFrame};
use nemosplat_scene::voxel::voxelize;

/// When the pooled static points are voxel-fused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FusePolicy {
    /// After every this many frames (and at the end): bounded memory for long videos.
    Every(usize),
    /// Once, at the end.
    AtEnd,
}

/// Builds a [`Scene4D`] frame by frame.
#[derive(Debug)]
pub struct SceneAssembler {
    sh_degree: usize,
    policy: FusePolicy,
    voxel: Option<f32>,
    /// Pooled static points `[M, 3]`, their raw channels `[M, C]` and log-confidences `[M]`.
    pts: Vec<f32>,
    feats: Vec<f32>,
    conf: Vec<f32>,
    dynamic: Vec<GaussianSet>,
    frames: Vec<SceneFrame>,
}

/// The voxel edge used when none was ever set (an empty scene).
const FALLBACK_VOXEL: f32 = 0.01;

impl SceneAssembler {
    /// An empty assembler for Gaussians of SH degree `sh_degree`; `voxel` is the fusion's
    /// voxel edge, or `None` until [`Self::set_voxel`] (e.g. once the first depth is known).
    pub fn new(sh_degree: usize, policy: FusePolicy, voxel: Option<f32>) -> Self {
        SceneAssembler {
            sh_degree,
            policy,
            voxel,
            pts: Vec::new(),
            feats: Vec::new(),
            conf: Vec::new(),
            dynamic: Vec::new(),
            frames: Vec::new(),
        }
    }

    /// The voxel edge, once set.
    pub fn voxel(&self) -> Option<f32> {
        self.voxel
    }

    /// Sets the voxel edge.
    pub fn set_voxel(&mut self, voxel: f32) {
        self.voxel = Some(voxel);
    }

    /// Frames pushed so far.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether no frame was pushed.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Pools one static point: `mean: [3]`, `raw: [C]` channels, log-confidence `conf`.
    pub fn push_static(&mut self, mean: &[f32], raw: impl IntoIterator<Item = f32>, conf: f32) {
        self.pts.extend_from_slice(mean);
        self.feats.extend(raw);
        self.conf.push(conf);
    }

    /// Ends a frame: its dynamic set and camera; fuses the pool when the policy says so.
    pub fn push_frame(&mut self, frame: SceneFrame, dynamic: GaussianSet) -> Result<()> {
        self.dynamic.push(dynamic);
        self.frames.push(frame);
        if let FusePolicy::Every(k) = self.policy {
            if self.frames.len().is_multiple_of(k.max(1)) {
                self.fuse()?;
            }
        }
        Ok(())
    }

    fn fuse(&mut self) -> Result<()> {
        if self.conf.is_empty() {
            return Ok(());
        }
        let v = voxelize(
            &self.pts,
            &self.feats,
            &self.conf,
            self.voxel.unwrap_or(FALLBACK_VOXEL),
        )?;
        self.pts = v.means;
        self.feats = v.feats;
        self.conf = v.conf_lse;
        Ok(())
    }

    /// Fuses what is pooled and returns the scene; open water renders at `water_depth`.
    pub fn finish(mut self, water_depth: f32) -> Result<Scene4D> {
        self.fuse()?;
        let static_set = if self.conf.is_empty() {
            GaussianSet::default()
        } else {
            GaussianSet::activate(&self.pts, &self.feats, self.sh_degree, 0.0)?
        };
        Ok(Scene4D::new(
            static_set,
            self.dynamic,
            self.frames,
            water_depth,
            Composite::Threshold,
        ))
    }
}
