//! The refined medium (paper, Eq. underwater_formation, with SeaSplat's and WaterSplatting's
//! smooth water): per frame and channel a global attenuation `beta_D` and backscatter `beta_B`
//! (log-parameterised, so they stay positive) times one smooth residual field shared by every
//! frame, a `GH x GW x 3` grid in image space (log, bilinear): the water's variation across the
//! view (lighting cones, depth-dependent colour) that the per-frame globals cannot hold. `B_inf`
//! is per frame. Initialised from the network's per-pixel medium: the globals from the mean of
//! each frame's maps, the residual at zero.

/// The medium's parameters.
#[derive(Clone, Debug)]
pub struct MediumField {
    /// `[F, 3]` log `beta_D` and log `beta_B`.
    pub log_beta_d: Vec<f32>,
    pub log_beta_b: Vec<f32>,
    /// `[F, 3]`
    pub b_inf: Vec<f32>,
    /// `[GH, GW, 3]` log residuals.
    pub res_d: Vec<f32>,
    pub res_b: Vec<f32>,
    pub grid: (usize, usize),
}

/// Gradients of [`MediumField`]'s arrays, same shapes.
#[derive(Clone, Debug)]
pub struct MediumGrad {
    pub log_beta_d: Vec<f32>,
    pub log_beta_b: Vec<f32>,
    pub b_inf: Vec<f32>,
    pub res_d: Vec<f32>,
    pub res_b: Vec<f32>,
}

/// Bilinear taps of pixel centre `x` of `n` onto `g` grid nodes (align_corners = false).
fn taps(x: usize, n: usize, g: usize) -> (usize, usize, f32) {
    let u = ((x as f32 + 0.5) / n as f32 * g as f32 - 0.5).clamp(0.0, (g - 1) as f32);
    let i0 = u.floor() as usize;
    let i1 = (i0 + 1).min(g - 1);
    (i0, i1, u - i0 as f32)
}

impl MediumField {
    /// Frames' globals from the means of their maps (`beta_d`, `beta_b`: `[H, W, 3]` each).
    pub fn from_maps(maps: &[(Vec<f32>, Vec<f32>, [f32; 3])], grid: (usize, usize)) -> Self {
        let mean = |v: &[f32], c: usize| -> f32 {
            let n = (v.len() / 3).max(1);
            let s: f64 = v.iter().skip(c).step_by(3).map(|&x| f64::from(x)).sum();
            ((s / n as f64) as f32).max(1e-4)
        };
        let mut f = MediumField {
            log_beta_d: Vec::new(),
            log_beta_b: Vec::new(),
            b_inf: Vec::new(),
            res_d: vec![0.0; 3 * grid.0 * grid.1],
            res_b: vec![0.0; 3 * grid.0 * grid.1],
            grid,
        };
        for (bd, bb, b) in maps {
            for c in 0..3 {
                f.log_beta_d.push(mean(bd, c).ln());
                f.log_beta_b.push(mean(bb, c).ln());
                f.b_inf.push(b[c].clamp(0.0, 1.0));
            }
        }
        f
    }

    /// Zero gradients.
    pub fn zero_grad(&self) -> MediumGrad {
        MediumGrad {
            log_beta_d: vec![0.0; self.log_beta_d.len()],
            log_beta_b: vec![0.0; self.log_beta_b.len()],
            b_inf: vec![0.0; self.b_inf.len()],
            res_d: vec![0.0; self.res_d.len()],
            res_b: vec![0.0; self.res_b.len()],
        }
    }

    /// Frame `i`'s `B_inf`.
    pub fn b_inf(&self, i: usize) -> [f32; 3] {
        [
            self.b_inf[3 * i],
            self.b_inf[3 * i + 1],
            self.b_inf[3 * i + 2],
        ]
    }

    /// Frame `i`'s per-pixel `(beta_D, beta_B)` at `w x h`, each `[H, W, 3]`.
    pub fn maps(&self, i: usize, w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
        use rayon::prelude::*;
        let (gh, gw) = self.grid;
        let mut bd = vec![0.0; 3 * w * h];
        let mut bb = vec![0.0; 3 * w * h];
        // Rows on every core (each pixel's value depends on nothing else: the same bits).
        let row = (3 * w).max(1);
        bd.par_chunks_mut(row)
            .zip(bb.par_chunks_mut(row))
            .enumerate()
            .for_each(|(y, (bd, bb))| {
                let (y0, y1, fy) = taps(y, h, gh);
                for x in 0..w {
                    let (x0, x1, fx) = taps(x, w, gw);
                    for c in 0..3 {
                        let at = |g: &[f32]| {
                            let v = |yy: usize, xx: usize| g[3 * (yy * gw + xx) + c];
                            (1.0 - fy) * ((1.0 - fx) * v(y0, x0) + fx * v(y0, x1))
                                + fy * ((1.0 - fx) * v(y1, x0) + fx * v(y1, x1))
                        };
                        let k = 3 * x + c;
                        bd[k] = (self.log_beta_d[3 * i + c] + at(&self.res_d)).exp();
                        bb[k] = (self.log_beta_b[3 * i + c] + at(&self.res_b)).exp();
                    }
                }
            });
        (bd, bb)
    }

    /// Adds the gradients of frame `i` from per-pixel gradients `d_beta_d`, `d_beta_b`
    /// (`[H, W, 3]`, at the maps `bd`, `bb` of [`Self::maps`]) and `d_b_inf`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        i: usize,
        w: usize,
        h: usize,
        (bd, bb): (&[f32], &[f32]),
        (d_bd, d_bb): (&[f32], &[f32]),
        d_b_inf: [f32; 3],
        g: &mut MediumGrad,
    ) {
        let (gh, gw) = self.grid;
        for y in 0..h {
            let (y0, y1, fy) = taps(y, h, gh);
            for x in 0..w {
                let (x0, x1, fx) = taps(x, w, gw);
                for c in 0..3 {
                    let k = 3 * (y * w + x) + c;
                    // d/d log beta = beta * d/d beta.
                    let gd = d_bd[k] * bd[k];
                    let gb = d_bb[k] * bb[k];
                    g.log_beta_d[3 * i + c] += gd;
                    g.log_beta_b[3 * i + c] += gb;
                    for (yy, wy) in [(y0, 1.0 - fy), (y1, fy)] {
                        for (xx, wx) in [(x0, 1.0 - fx), (x1, fx)] {
                            let q = 3 * (yy * gw + xx) + c;
                            g.res_d[q] += wy * wx * gd;
                            g.res_b[q] += wy * wx * gb;
                        }
                    }
                }
            }
        }
        for c in 0..3 {
            g.b_inf[3 * i + c] += d_b_inf[c];
        }
    }

    /// Regularisers with their gradients added to `g`: `L_TV` on the residual grids (mean
    /// absolute difference of neighbours) weighted `tv`, `L_Jerlov` on frame `i`'s global
    /// attenuation (`beta_R >= beta_G >= beta_B`) weighted `jerlov`. Returns their value.
    pub fn regularise(&self, i: usize, tv: f32, jerlov: f32, g: &mut MediumGrad) -> f64 {
        let (gh, gw) = self.grid;
        let mut total = 0.0f64;
        let pairs = ((gh - 1) * gw + gh * (gw - 1)).max(1) as f32 * 3.0;
        for (res, gres) in [(&self.res_d, &mut g.res_d), (&self.res_b, &mut g.res_b)] {
            for y in 0..gh {
                for x in 0..gw {
                    for c in 0..3 {
                        let a = 3 * (y * gw + x) + c;
                        for b in [
                            (x + 1 < gw).then(|| 3 * (y * gw + x + 1) + c),
                            (y + 1 < gh).then(|| 3 * ((y + 1) * gw + x) + c),
                        ]
                        .into_iter()
                        .flatten()
                        {
                            let d = res[a] - res[b];
                            total += f64::from(tv * d.abs() / pairs);
                            let s = tv * d.signum() / pairs;
                            gres[a] += s;
                            gres[b] -= s;
                        }
                    }
                }
            }
        }
        let l = &self.log_beta_d[3 * i..3 * i + 3];
        let beta = [l[0].exp(), l[1].exp(), l[2].exp()];
        for (hi, lo) in [(0usize, 1usize), (1, 2)] {
            let v = beta[lo] - beta[hi];
            if v > 0.0 {
                total += f64::from(jerlov * v);
                g.log_beta_d[3 * i + lo] += jerlov * beta[lo];
                g.log_beta_d[3 * i + hi] -= jerlov * beta[hi];
            }
        }
        total
    }
}
