//! The temporal smoothness prior between neighbouring frames' dynamic sets (issue 14, item 2;
//! the paper's dynamic sets `G_dyn,i` are per frame, with no correspondence between frames).
//!
//! Each fitted frame's dynamic set is stepped only when its frame is drawn (about `steps /
//! frames` times) and sees only that frame's pixels, so nothing ties a fish's Gaussians in frame
//! `i` to the same fish in frame `i + 1`. The prior links every dynamic Gaussian `a` of frame
//! `i` to its nearest dynamic Gaussian `b` (world position) in each neighbouring fitted frame,
//! when `b` lies within the link radius `r` (a moving animal moves little between neighbouring
//! frames of a video; a Gaussian with no partner within `r`, something entering or leaving the
//! view, is left alone), and charges
//!
//! `L_temp = lambda / (N_i n_i) sum_(a, b) [ |mu_a - mu_b|^2 / r^2 + |c_a - c_b|^2
//!            + |s_a - s_b|^2 / 9 + (o_a - o_b)^2 ]`
//!
//! with `mu` the centre, `c` the SH DC colour (`C0 * sh_dc`: the view-independent colour), `s`
//! the log-scales (`/ 9`: a factor `e^3` apart costs 1, as a full link does), `o` the opacity,
//! `N_i` the frame's dynamic count and `n_i` its number of neighbours. Every term is 1 at its
//! natural limit, so `lambda` is the prior's one weight. It is first order (neighbours close,
//! alike), the smoothness ST-GS and 4DGS put on their motion fields, written for sets without
//! correspondences: the partners are found again at every step from the current positions, and
//! only frame `i`'s side is stepped (its neighbours' are constants); every pair is pulled from
//! both ends over an epoch.

use nemosplat_splat::{Gaussians, Real};
use std::collections::HashMap;

/// `C0`, the degree-0 SH basis: colour = 0.5 + C0 * sh_dc.
const C0: f64 = nemosplat_splat::sh::SH_C0;

/// Gradient of the prior with respect to one frame's dynamic set: `means [N, 3]`, `log_scales
/// [N, 3]`, `opacity_logits [N]`, `sh_dc [N, 3]` (the DC coefficients; higher ones get none).
#[derive(Clone, Debug, PartialEq)]
pub struct TemporalGrad<T> {
    pub means: Vec<T>,
    pub log_scales: Vec<T>,
    pub opacity_logits: Vec<T>,
    pub sh_dc: Vec<T>,
}

/// The prior's value, its gradient and how many links it found.
#[derive(Clone, Debug, PartialEq)]
pub struct TemporalPrior<T> {
    pub loss: T,
    pub grad: TemporalGrad<T>,
    pub links: usize,
}

/// Uniform grid over `g`'s centres with cells of side `cell`: the nearest centre within
/// `cell` of a query lies in the 27 cells around the query's.
struct Grid {
    cell: f64,
    cells: HashMap<[i64; 3], Vec<u32>>,
}

impl Grid {
    fn key(p: [f64; 3], cell: f64) -> [i64; 3] {
        p.map(|v| (v / cell).floor() as i64)
    }

    fn new<T: Real>(g: &Gaussians<T>, cell: f64) -> Self {
        let mut cells: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        for b in 0..g.len() {
            cells
                .entry(Self::key(centre(g, b), cell))
                .or_default()
                .push(b as u32);
        }
        Grid { cell, cells }
    }

    /// The nearest centre of `g` to `p` within the cell size (ties: the lower index).
    fn nearest<T: Real>(&self, g: &Gaussians<T>, p: [f64; 3]) -> Option<usize> {
        let k = Self::key(p, self.cell);
        let mut best: Option<(f64, usize)> = None;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some(list) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) else {
                        continue;
                    };
                    for &b in list {
                        let q = centre(g, b as usize);
                        let d2: f64 = (0..3).map(|a| (p[a] - q[a]) * (p[a] - q[a])).sum();
                        let better = match best {
                            None => true,
                            Some((bd, bi)) => d2 < bd || (d2 == bd && (b as usize) < bi),
                        };
                        if better {
                            best = Some((d2, b as usize));
                        }
                    }
                }
            }
        }
        best.filter(|&(d2, _)| d2 <= self.cell * self.cell)
            .map(|(_, b)| b)
    }
}

fn centre<T: Real>(g: &Gaussians<T>, i: usize) -> [f64; 3] {
    [0, 1, 2].map(|a| g.means[3 * i + a].f64())
}

fn sigmoid<T: Real>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}

/// The prior of frame `own`'s dynamic set against its `neighbours`' (the previous and next
/// fitted frames'), links cut at `radius` (world units, > 0), weighted by `lambda`.
pub fn temporal_prior<T: Real>(
    own: &Gaussians<T>,
    neighbours: &[&Gaussians<T>],
    radius: f64,
    lambda: f64,
) -> TemporalPrior<T> {
    let n = own.len();
    let zero = T::zero();
    let mut grad = TemporalGrad {
        means: vec![zero; 3 * n],
        log_scales: vec![zero; 3 * n],
        opacity_logits: vec![zero; n],
        sh_dc: vec![zero; 3 * n],
    };
    let live: Vec<&&Gaussians<T>> = neighbours.iter().filter(|g| !g.is_empty()).collect();
    if n == 0 || live.is_empty() || !(radius > 0.0 && radius.is_finite()) || lambda == 0.0 {
        return TemporalPrior {
            loss: zero,
            grad,
            links: 0,
        };
    }
    let norm = T::c(lambda / (n * live.len()) as f64);
    let two = T::c(2.0);
    let (inv_r2, inv_9, c0) = (T::c(1.0 / (radius * radius)), T::c(1.0 / 9.0), T::c(C0));
    let ka = 3 * own.num_coeffs();
    let mut loss = zero;
    let mut links = 0;
    for nb in live {
        let grid = Grid::new(nb, radius);
        let kb = 3 * nb.num_coeffs();
        for a in 0..n {
            let Some(b) = grid.nearest(nb, centre(own, a)) else {
                continue;
            };
            links += 1;
            let mut term = zero;
            for d in 0..3 {
                let dm = own.means[3 * a + d] - nb.means[3 * b + d];
                term = term + dm * dm * inv_r2;
                grad.means[3 * a + d] = grad.means[3 * a + d] + norm * two * dm * inv_r2;
                let ds = own.log_scales[3 * a + d] - nb.log_scales[3 * b + d];
                term = term + ds * ds * inv_9;
                grad.log_scales[3 * a + d] = grad.log_scales[3 * a + d] + norm * two * ds * inv_9;
                let dc = c0 * (own.sh[ka * a + d] - nb.sh[kb * b + d]);
                term = term + dc * dc;
                grad.sh_dc[3 * a + d] = grad.sh_dc[3 * a + d] + norm * two * dc * c0;
            }
            let (oa, ob) = (
                sigmoid(own.opacity_logits[a]),
                sigmoid(nb.opacity_logits[b]),
            );
            let dop = oa - ob;
            term = term + dop * dop;
            grad.opacity_logits[a] =
                grad.opacity_logits[a] + norm * two * dop * oa * (T::one() - oa);
            loss = loss + term;
        }
    }
    TemporalPrior {
        loss: norm * loss,
        grad,
        links,
    }
}
