//! Adam (Kingma and Ba 2015) over plain slices, as 3DGS optimises its Gaussians: one state per
//! parameter array, a learning rate per array, bias-corrected moments.

/// Moments of one parameter array.
#[derive(Clone, Debug, Default)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: Vec<u32>,
}

const B1: f32 = 0.9;
const B2: f32 = 0.999;
const EPS: f32 = 1e-15;

/// `1 / (1 - beta^t)` for both moments, for the step counts where it differs from 1 in f32.
fn bias_table() -> &'static [(f32, f32)] {
    static TABLE: std::sync::OnceLock<Vec<(f32, f32)>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..20_000i32)
            .map(|t| {
                if t == 0 {
                    (1.0, 1.0)
                } else {
                    (
                        (1.0 / (1.0 - f64::from(B1).powi(t))) as f32,
                        (1.0 / (1.0 - f64::from(B2).powi(t))) as f32,
                    )
                }
            })
            .collect()
    })
}

impl Adam {
    /// State for `n` parameters.
    pub fn new(n: usize) -> Self {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: vec![0; n],
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// One step `x -= lr * m_hat / (sqrt(v_hat) + eps)` on the entries of `x` whose `grad` is
    /// given; each entry counts its own steps (a Gaussian seen in few frames is not damped by
    /// the steps that never touched it, as in sparse Adam). `grad.len() == x.len()`.
    pub fn step(&mut self, x: &mut [f32], grad: &[f32], lr: f32) {
        self.step_with(x, grad, |_| lr);
    }

    /// [`Self::step`] with a learning rate per entry, `lr(index)`.
    pub fn step_with(&mut self, x: &mut [f32], grad: &[f32], lr: impl Fn(usize) -> f32 + Sync) {
        use rayon::prelude::*;
        debug_assert_eq!(
            x.len(),
            grad.len(),
            "Adam: parameter and gradient lengths differ"
        );
        let n = x.len().min(grad.len()).min(self.m.len());
        let table = bias_table();
        x[..n]
            .par_iter_mut()
            .zip(self.m[..n].par_iter_mut())
            .zip(self.v[..n].par_iter_mut())
            .zip(self.t[..n].par_iter_mut())
            .enumerate()
            .with_min_len(4096)
            .for_each(|(i, (((x, m), v), t))| {
                let (g, rate) = (grad[i], lr(i));
                if g == 0.0 || !g.is_finite() || rate == 0.0 {
                    return;
                }
                *t = t.saturating_add(1);
                *m = B1 * *m + (1.0 - B1) * g;
                *v = B2 * *v + (1.0 - B2) * g * g;
                let (c1, c2) = table.get(*t as usize).copied().unwrap_or((1.0, 1.0));
                *x -= rate * (*m * c1) / ((*v * c2).sqrt() + EPS);
            });
    }

    /// Keeps the state of the entries `keep` (each `per` values wide, in order) and appends
    /// fresh state for `added` new entries: what densification does to the moments.
    pub fn reindex(&mut self, keep: &[usize], per: usize, added: usize) {
        let pick = |v: &Vec<f32>| -> Vec<f32> {
            keep.iter()
                .flat_map(|&i| v[per * i..per * i + per].iter().copied())
                .chain(std::iter::repeat_n(0.0, per * added))
                .collect()
        };
        let t: Vec<u32> = keep
            .iter()
            .flat_map(|&i| self.t[per * i..per * i + per].iter().copied())
            .chain(std::iter::repeat_n(0, per * added))
            .collect();
        self.m = pick(&self.m);
        self.v = pick(&self.v);
        self.t = t;
    }
}
