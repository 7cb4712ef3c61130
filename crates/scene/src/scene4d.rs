//! The 4D scene (paper, Problem Formulation): one global static set plus a dynamic set per
//! frame; frame `i` renders the union `G_static ∪ G_dyn,i` to the water-free `J_GS,i`, and the
//! formation model with the frame's medium gives `I_obs,i`. Any pose renders the static set (a
//! novel view without the moving objects) or it plus a chosen frame's dynamic set.
//!
//! Depth for the formation model is the rendered expected depth where the alpha is at least one
//! half, and `water_depth` elsewhere (open water), the convention of the synthetic data
//! (docs/DATASET.md).

use crate::gaussian::GaussianSet;
use crate::{Result, SceneError};
use nemosplat_medium::{form, Medium};
use nemosplat_splat::{
    project, render_layers, render_with_overlay, Camera, Gaussians, Images, RenderSettings,
};

/// One frame of the scene.
#[derive(Clone, Debug)]
pub struct SceneFrame {
    pub camera: Camera<f32>,
    pub stamp: f64,
    /// The frame's water (none: render without water only).
    pub medium: Option<Medium>,
}

/// Whether a rendering includes the water.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Water {
    /// The pristine `J`.
    Without,
    /// `J` degraded by the medium (`I_obs`).
    With,
}

/// Which Gaussians a rendering uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Content {
    StaticOnly,
    /// The static set and frame `i`'s dynamic set.
    WithDynamicOf(usize),
}

/// What [`Scene4D::render`] returns, `[H, W, 3]` / `[H, W]`.
#[derive(Clone, Debug)]
pub struct Rendered {
    pub width: usize,
    pub height: usize,
    /// `J` (black where nothing is).
    pub clean: Vec<f32>,
    /// `I_obs` when rendered with water.
    pub observed: Option<Vec<f32>>,
    pub alpha: Vec<f32>,
    /// Formation-model depth (see the module docs).
    pub depth: Vec<f32>,
}

/// How the formation model meets the rasterizer's partial coverage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Composite {
    /// The feed-forward convention: the expected depth where the alpha is at least one half,
    /// `water_depth` elsewhere, the whole pixel through the medium at that depth.
    #[default]
    Threshold,
    /// The test-time refinement's: the covered part `alpha` of the ray meets the surface at the
    /// expected depth, the rest is open water, `I = rgb e^{-beta_D z} + B_inf (1 - alpha
    /// e^{-beta_B z})` (`rgb` premultiplied); a ray that meets nothing is exactly `B_inf`.
    Coverage,
}

/// The scene. The static set is kept in both layouts, AnySplat's (`GaussianSet`, what fusion,
/// the colour fit and the PLY writer use) and the rasterizer's (converted once when the set is
/// set, not on every render); change it through [`Scene4D::set_static`] or
/// [`Scene4D::update_static`], which keep the two in step.
#[derive(Clone, Debug)]
pub struct Scene4D {
    static_set: GaussianSet,
    static_splat: Gaussians<f32>,
    pub dynamic: Vec<GaussianSet>,
    pub frames: Vec<SceneFrame>,
    pub water_depth: f32,
    pub composite: Composite,
}

impl Scene4D {
    pub fn new(
        static_set: GaussianSet,
        dynamic: Vec<GaussianSet>,
        frames: Vec<SceneFrame>,
        water_depth: f32,
        composite: Composite,
    ) -> Self {
        Scene4D {
            static_splat: static_set.to_splat(),
            static_set,
            dynamic,
            frames,
            water_depth,
            composite,
        }
    }

    /// The static set (AnySplat's layout).
    pub fn static_set(&self) -> &GaussianSet {
        &self.static_set
    }

    /// The static set in the rasterizer's layout.
    pub fn static_splat(&self) -> &Gaussians<f32> {
        &self.static_splat
    }

    /// Replaces the static set.
    pub fn set_static(&mut self, set: GaussianSet) {
        self.static_splat = set.to_splat();
        self.static_set = set;
    }

    /// Changes the static set in place (then converts it once).
    pub fn update_static<R>(&mut self, change: impl FnOnce(&mut GaussianSet) -> R) -> R {
        let r = change(&mut self.static_set);
        self.static_splat = self.static_set.to_splat();
        r
    }

    /// Frame `i`'s dynamic set in the rasterizer's layout (`None` when it has none).
    fn dynamic_splat(&self, i: usize) -> Result<Option<Gaussians<f32>>> {
        let d = self.dynamic.get(i).ok_or_else(|| {
            SceneError::Invalid(format!("no frame {i} ({} frames)", self.dynamic.len()))
        })?;
        if d.is_empty() {
            return Ok(None);
        }
        if !self.static_set.is_empty() && d.sh_degree != self.static_set.sh_degree {
            return Err(SceneError::Invalid(format!(
                "SH degree {} and {} cannot be merged",
                self.static_set.sh_degree, d.sh_degree
            )));
        }
        Ok(Some(d.to_splat()))
    }

    /// Renders `content` from `camera`; with water, `medium` is required. The static and the
    /// dynamic set are rendered as layers of one set (static first), never copied into one.
    pub fn render(
        &self,
        camera: &Camera<f32>,
        content: Content,
        water: Water,
        medium: Option<&Medium>,
    ) -> Result<Rendered> {
        let settings = RenderSettings::default();
        let dynamic = match content {
            Content::WithDynamicOf(i) => self.dynamic_splat(i)?,
            Content::StaticOnly => None,
        };
        let r = match &dynamic {
            Some(d) => render_layers(&[&self.static_splat, d], camera, &settings)?,
            None => render_layers(&[&self.static_splat], camera, &settings)?,
        };
        self.finish(r.images, water, medium)
    }

    /// Frame `i`'s content (static + its dynamic set, with water when asked) and the static set
    /// alone (without water), both from `camera`: the same two images as two [`Self::render`]
    /// calls, with the static set projected, binned and composited once; only the tiles the
    /// dynamic set touches are composited again ([`render_with_overlay`]).
    pub fn render_with_static(
        &self,
        camera: &Camera<f32>,
        i: usize,
        water: Water,
        medium: Option<&Medium>,
    ) -> Result<(Rendered, Rendered)> {
        let settings = RenderSettings::default();
        let t0 = std::time::Instant::now();
        let static_proj = project(&self.static_splat, camera, &settings)?;
        tracing::debug!(
            project_ms = t0.elapsed().as_secs_f64() * 1e3,
            "static projection"
        );
        let dynamic = match self.dynamic_splat(i)? {
            Some(d) => project(&d, camera, &settings)?,
            None => Vec::new(),
        };
        let (only, full) = render_with_overlay(static_proj, &dynamic, camera, &settings)?;
        tracing::debug!(
            frame = i,
            static_visible = only.num_visible(),
            static_total = self.static_splat.len(),
            intersections = only.num_intersections(),
            bin_ms = only.timings.bin_ms,
            raster_ms = only.timings.raster_ms,
            "static render"
        );
        let full = self.finish(full, water, medium)?;
        let only = self.finish(only.images, Water::Without, None)?;
        Ok((full, only))
    }

    /// The render's images as a [`Rendered`]: depth with the water depth where the render is
    /// transparent, and the formation model applied when `water`.
    fn finish(&self, im: Images<f32>, water: Water, medium: Option<&Medium>) -> Result<Rendered> {
        let depth: Vec<f32> = im
            .depth_expected
            .iter()
            .zip(&im.alpha)
            .map(|(&d, &a)| if a >= 0.5 { d } else { self.water_depth })
            .collect();
        let observed = match water {
            Water::Without => None,
            Water::With => {
                let m = medium.ok_or_else(|| {
                    SceneError::Invalid("rendering with water needs a medium".into())
                })?;
                Some(match self.composite {
                    Composite::Threshold => form(&im.rgb, &depth, m)?,
                    Composite::Coverage => {
                        form_coverage(&im.rgb, &im.alpha, &im.depth_expected, m)?
                    }
                })
            }
        };
        Ok(Rendered {
            width: im.width,
            height: im.height,
            clean: im.rgb,
            observed,
            alpha: im.alpha,
            depth,
        })
    }

    /// Frame `i` as it was seen: static + its dynamic set, with its own medium when `water`.
    pub fn render_frame(&self, i: usize, water: Water) -> Result<Rendered> {
        let f = self.frames.get(i).ok_or_else(|| {
            SceneError::Invalid(format!("no frame {i} ({} frames)", self.frames.len()))
        })?;
        self.render(
            &f.camera,
            Content::WithDynamicOf(i),
            water,
            f.medium.as_ref(),
        )
    }

    /// Number of Gaussians: static and per frame dynamic.
    pub fn counts(&self) -> (usize, Vec<usize>) {
        (
            self.static_set.len(),
            self.dynamic.iter().map(|d| d.len()).collect(),
        )
    }
}

/// [`Composite::Coverage`]: `rgb: [H, W, 3]` premultiplied, `alpha`, `depth: [H, W]` expected.
pub fn form_coverage(rgb: &[f32], alpha: &[f32], depth: &[f32], m: &Medium) -> Result<Vec<f32>> {
    m.validate()?;
    let n = m.width * m.height;
    if rgb.len() != 3 * n || alpha.len() != n || depth.len() != n {
        return Err(SceneError::Invalid(format!(
            "coverage formation: {} / {} / {} values for a {}x{} medium",
            rgb.len(),
            alpha.len(),
            depth.len(),
            m.width,
            m.height
        )));
    }
    let mut out = vec![0f32; 3 * n];
    for p in 0..n {
        let z = depth[p].max(0.0);
        for c in 0..3 {
            let k = 3 * p + c;
            let ed = (-m.beta_d[k] * z).exp();
            let eb = (-m.beta_b[k] * z).exp();
            out[k] = rgb[k] * ed + m.b_inf[c] * (1.0 - alpha[p] * eb);
        }
    }
    Ok(out)
}
