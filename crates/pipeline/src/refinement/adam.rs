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

/// One entry's step from its gradient `g` (finite, non-zero) at rate `lr`.
#[inline(always)]
fn update(
    x: &mut f32,
    m: &mut f32,
    v: &mut f32,
    t: &mut u32,
    g: f32,
    lr: f32,
    table: &[(f32, f32)],
) {
    if lr == 0.0 {
        return;
    }
    *t = t.saturating_add(1);
    *m = B1 * *m + (1.0 - B1) * g;
    *v = B2 * *v + (1.0 - B2) * g * g;
    let (c1, c2) = table.get(*t as usize).copied().unwrap_or((1.0, 1.0));
    *x -= lr * (*m * c1) / ((*v * c2).sqrt() + EPS);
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

    /// [`Self::step`] with a learning rate per entry, `lr(index)` (asked only for entries with
    /// a gradient).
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
                let g = grad[i];
                if g == 0.0 || !g.is_finite() {
                    return;
                }
                update(x, m, v, t, g, lr(i), table);
            });
    }

    /// [`Self::step`] with the learning rate of entry `i` `row_rates[i % row_rates.len()]`: for
    /// parameters stored a row per Gaussian (SH coefficients) with a rate per column. Walks the
    /// rows, so no entry computes its column (a division a coefficient, most of the SH
    /// update's time); the same bits as [`Self::step_with`] with that rate.
    pub fn step_rows(&mut self, x: &mut [f32], grad: &[f32], row_rates: &[f32]) {
        use rayon::prelude::*;
        debug_assert_eq!(
            x.len(),
            grad.len(),
            "Adam: parameter and gradient lengths differ"
        );
        let r = row_rates.len().max(1);
        let n = x.len().min(grad.len()).min(self.m.len());
        let table = bias_table();
        x[..n]
            .par_chunks_mut(r)
            .zip(self.m[..n].par_chunks_mut(r))
            .zip(self.v[..n].par_chunks_mut(r))
            .zip(self.t[..n].par_chunks_mut(r))
            .zip(grad[..n].par_chunks(r))
            .with_min_len(4096 / r + 1)
            .for_each(|((((x, m), v), t), g)| {
                // A last, shorter row (when `n` is not whole rows) has the first columns' rates.
                for j in 0..g.len() {
                    if g[j] == 0.0 || !g[j].is_finite() {
                        continue;
                    }
                    update(
                        &mut x[j],
                        &mut m[j],
                        &mut v[j],
                        &mut t[j],
                        g[j],
                        row_rates[j],
                        table,
                    );
                }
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

#[cfg(test)]
#[allow(clippy::expect_used)]
mod tests {
    use super::*;

    /// `step_rows` against `step_with` with the column's rate, over several steps with zero,
    /// non-finite and ordinary gradients and a zero-rate column: every bit of the parameters
    /// and moments.
    #[test]
    fn row_rates_give_the_bits_of_per_entry_rates() {
        let cols = 12;
        let rows = 1500;
        let n = rows * cols;
        let rates: Vec<f32> = (0..cols)
            .map(|j| if j >= 9 { 0.0 } else { 1e-3 * (1 + j) as f32 })
            .collect();
        let mut xa: Vec<f32> = (0..n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let mut xb = xa.clone();
        let (mut a, mut b) = (Adam::new(n), Adam::new(n));
        for step in 0..4 {
            let grad: Vec<f32> = (0..n)
                .map(|i| match (i + step) % 23 {
                    0 => 0.0,
                    1 => f32::NAN,
                    2 => f32::INFINITY,
                    k => (k as f32 - 11.0) * 1e-2 * (1.0 + step as f32),
                })
                .collect();
            a.step_rows(&mut xa, &grad, &rates);
            b.step_with(&mut xb, &grad, |i| rates[i % cols]);
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        assert_eq!(bits(&xa), bits(&xb), "parameters differ");
        assert_eq!(bits(&a.m), bits(&b.m), "first moments differ");
        assert_eq!(bits(&a.v), bits(&b.v), "second moments differ");
        assert_eq!(a.t, b.t, "step counts differ");
        assert!(
            a.t.iter().skip(9).step_by(cols).all(|&t| t == 0),
            "a zero-rate column was stepped"
        );
    }
}
