//! The static seabed scenes of the three presets, built from Gaussians: a fractal heightfield
//! covered with flat surface-aligned discs, and on it boulders and cobbles (`boulder`), branching
//! and mound corals around a reef (`coral`), or dark sediment with rocks and sponges (`deepsea`).
//! Beyond the seabed's edge there is nothing: open water. Colours are the water-free radiance J,
//! with a fixed overhead light baked in (Lambert plus ambient) so the relief reads in the images.

use super::build::{
    add, dot, fibonacci_sphere, frame_from_z, mix, normalize, rotate_frame, scale, tint, Builder,
    V3,
};
use super::noise::{fbm2, fbm3, value2};
use super::Preset;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Colour of the algae that grow on the tops of shallow-water rocks.
const ALGAE: V3 = [0.35, 0.5, 0.25];

/// Direction towards the (baked) light.
const LIGHT: V3 = [0.28, 0.18, 0.94];

fn shade(c: V3, n: V3, ambient: f64) -> V3 {
    let l = normalize(LIGHT);
    tint(c, ambient + (1.0 - ambient) * dot(normalize(n), l).max(0.0))
}

/// The seabed's height field.
#[derive(Clone, Debug)]
pub struct Terrain {
    pub seed: u64,
    /// Relief amplitude (m) and horizontal feature size (m).
    pub amplitude: f64,
    pub feature: f64,
    /// Half-size of the square covered by seabed Gaussians (m).
    pub extent: f64,
    /// A raised mound `(x, y, radius, height)` (the coral reef).
    pub mound: Option<(f64, f64, f64, f64)>,
}

impl Terrain {
    /// Height of the seabed at `(x, y)`.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let mut z = self.amplitude * fbm2(self.seed, x / self.feature, y / self.feature, 4);
        if let Some((mx, my, r, h)) = self.mound {
            let d2 = ((x - mx).powi(2) + (y - my).powi(2)) / (r * r);
            z += h * (-d2 * 1.5).exp();
        }
        z
    }
    /// Upward unit normal at `(x, y)` (central differences).
    pub fn normal(&self, x: f64, y: f64) -> V3 {
        let e = 0.02;
        let dx = (self.height(x + e, y) - self.height(x - e, y)) / (2.0 * e);
        let dy = (self.height(x, y + e) - self.height(x, y - e)) / (2.0 * e);
        normalize([-dx, -dy, 1.0])
    }
}

/// The static scene of a preset and its terrain.
pub fn build(preset: Preset, seed: u64, rng: &mut ChaCha8Rng) -> (Builder, Terrain) {
    match preset {
        Preset::Boulder => boulder(seed, rng),
        Preset::Coral => coral(seed, rng),
        Preset::Deepsea => deepsea(seed, rng),
    }
}

/// The boulder preset's static scene and terrain.
fn boulder(seed: u64, rng: &mut ChaCha8Rng) -> (Builder, Terrain) {
    let mut b = Builder::default();
    let t = Terrain {
        seed: seed ^ 0x5eab,
        amplitude: 0.35,
        feature: 4.0,
        extent: 13.0,
        mound: None,
    };
    seabed(&mut b, &t, 0.11, rng, |x, y, r| {
        // Sand with ripples and darker gravel patches.
        let ripple =
            (0.5 + 0.5 * ((x * 0.8 + y * 0.3) * 5.0 + 2.0 * fbm2(seed, x, y, 2)).sin()) * 0.12;
        let patch = fbm2(seed ^ 1, x / 1.5, y / 1.5, 3);
        let sand = [0.80, 0.73, 0.58];
        let gravel = [0.45, 0.42, 0.38];
        let c = mix(sand, gravel, (patch * 1.5).clamp(0.0, 1.0));
        tint(c, 0.82 + ripple + 0.10 * r)
    });
    for _ in 0..34 {
        let (x, y) = scatter(rng, 11.0);
        let s = rng.gen_range(0.35..1.1);
        let radii = [
            s * rng.gen_range(0.8..1.3),
            s * rng.gen_range(0.7..1.1),
            s * rng.gen_range(0.5..0.8),
        ];
        let grey = rng.gen_range(0.35..0.6);
        let warm = rng.gen_range(0.0..0.08);
        let colour = [grey + warm, grey + warm * 0.5, grey];
        rock(&mut b, &t, [x, y], radii, colour, 0.065, Some(ALGAE), rng);
    }
    for _ in 0..220 {
        let (x, y) = scatter(rng, 12.0);
        let s = rng.gen_range(0.06..0.18);
        let g = rng.gen_range(0.3..0.75);
        rock(
            &mut b,
            &t,
            [x, y],
            [s, s * 0.8, s * 0.6],
            [g, g * 0.95, g * 0.88],
            0.04,
            Some(ALGAE),
            rng,
        );
    }
    (b, t)
}

/// The coral preset's static scene and terrain.
fn coral(seed: u64, rng: &mut ChaCha8Rng) -> (Builder, Terrain) {
    let mut b = Builder::default();
    let t = Terrain {
        seed: seed ^ 0xc0a1,
        amplitude: 0.25,
        feature: 3.0,
        extent: 10.0,
        mound: Some((0.0, 0.0, 2.2, 0.9)),
    };
    seabed(&mut b, &t, 0.10, rng, |x, y, r| {
        let rubble = fbm2(seed ^ 2, x / 0.8, y / 0.8, 3);
        let sand = [0.86, 0.80, 0.66];
        let reef = [0.55, 0.47, 0.40];
        let d = (x * x + y * y).sqrt();
        let c = mix(sand, reef, ((2.8 - d) * 0.6 + rubble * 0.5).clamp(0.0, 1.0));
        tint(c, 0.85 + 0.15 * r)
    });
    let palette = [
        [0.95, 0.45, 0.55],
        [0.98, 0.60, 0.25],
        [0.65, 0.40, 0.85],
        [0.95, 0.85, 0.35],
        [0.40, 0.80, 0.75],
        [0.90, 0.30, 0.30],
    ];
    for k in 0..46 {
        let ang = rng.gen_range(0.0..std::f64::consts::TAU);
        let rad = 2.6 * rng.gen::<f64>().sqrt();
        let (x, y) = (rad * ang.cos(), rad * ang.sin());
        let base = [x, y, t.height(x, y) - 0.02];
        let c = palette[k % palette.len()];
        if k % 3 == 2 {
            mound_coral(&mut b, base, rng.gen_range(0.2..0.45), c, seed + k as u64);
        } else {
            branching_coral(&mut b, base, c, rng);
        }
    }
    for _ in 0..12 {
        let (x, y) = scatter(rng, 8.0);
        let s = rng.gen_range(0.3..0.7);
        let g = rng.gen_range(0.45..0.65);
        rock(
            &mut b,
            &t,
            [x, y],
            [s, s * 0.9, s * 0.6],
            [g, g * 0.9, g * 0.8],
            0.06,
            Some(ALGAE),
            rng,
        );
    }
    (b, t)
}

/// The deepsea preset's static scene and terrain.
fn deepsea(seed: u64, rng: &mut ChaCha8Rng) -> (Builder, Terrain) {
    let mut b = Builder::default();
    let t = Terrain {
        seed: seed ^ 0xdee9,
        amplitude: 0.5,
        feature: 5.0,
        extent: 12.0,
        mound: None,
    };
    seabed(&mut b, &t, 0.11, rng, |x, y, r| {
        let m = fbm2(seed ^ 3, x / 2.0, y / 2.0, 4);
        let mud = [0.36, 0.33, 0.30];
        let pale = [0.55, 0.52, 0.46];
        let c = mix(mud, pale, (0.5 + 0.8 * m).clamp(0.0, 1.0));
        tint(c, 0.8 + 0.2 * r)
    });
    for _ in 0..26 {
        let (x, y) = scatter(rng, 10.0);
        let s = rng.gen_range(0.25..0.9);
        let g = rng.gen_range(0.2..0.35);
        rock(
            &mut b,
            &t,
            [x, y],
            [s * 1.2, s, s * 0.7],
            [g, g, g * 1.05],
            0.065,
            None,
            rng,
        );
    }
    for k in 0..40 {
        let (x, y) = scatter(rng, 9.0);
        let base = [x, y, t.height(x, y) - 0.02];
        let c = if k % 2 == 0 {
            [0.92, 0.90, 0.82]
        } else {
            [0.95, 0.65, 0.45]
        };
        sponge(
            &mut b,
            base,
            rng.gen_range(0.25..0.7),
            rng.gen_range(0.05..0.12),
            c,
        );
    }
    (b, t)
}

fn scatter(rng: &mut ChaCha8Rng, r: f64) -> (f64, f64) {
    (rng.gen_range(-r..r), rng.gen_range(-r..r))
}

/// Covers the terrain with jittered surface discs; `colour(x, y, u)` with `u` a fine texture
/// noise in [-1, 1].
fn seabed(
    b: &mut Builder,
    t: &Terrain,
    spacing: f64,
    rng: &mut ChaCha8Rng,
    colour: impl Fn(f64, f64, f64) -> V3,
) {
    let n = (2.0 * t.extent / spacing).ceil() as usize;
    for i in 0..n {
        for j in 0..n {
            let x = -t.extent + (i as f64 + rng.gen_range(0.2..0.8)) * spacing;
            let y = -t.extent + (j as f64 + rng.gen_range(0.2..0.8)) * spacing;
            let nrm = t.normal(x, y);
            let f = frame_from_z(nrm, [1.0, 0.0, 0.0]);
            let f = rotate_frame(&f, nrm, rng.gen_range(0.0..std::f64::consts::PI));
            let s = spacing * rng.gen_range(0.6..0.85);
            // Fine texture from smooth noise (period ~1.5 disc spacings), not per-disc random
            // colours: overlapping discs then agree, so the surface looks the same from every
            // view whatever order the discs composite in.
            let c = colour(
                x,
                y,
                value2(t.seed ^ 0x7e47, x / (1.5 * spacing), y / (1.5 * spacing)),
            );
            b.push(
                [x, y, t.height(x, y)],
                [s, s * rng.gen_range(0.7..1.0), spacing * 0.12],
                &f,
                0.97,
                shade(c, nrm, 0.45),
            );
        }
    }
}

/// A bumpy ellipsoidal rock resting partly buried in the seabed.
fn rock(
    b: &mut Builder,
    t: &Terrain,
    xy: [f64; 2],
    radii: V3,
    colour: V3,
    spacing: f64,
    algae: Option<V3>,
    rng: &mut ChaCha8Rng,
) {
    let ground = t.height(xy[0], xy[1]);
    let centre = [xy[0], xy[1], ground + radii[2] * 0.35];
    let yaw = rng.gen_range(0.0..std::f64::consts::TAU);
    let (sy, cy) = yaw.sin_cos();
    let area = 4.0
        * std::f64::consts::PI
        * ((radii[0] * radii[1] + radii[1] * radii[2] + radii[0] * radii[2]) / 3.0);
    let n = ((area / (spacing * spacing)) as usize).max(24);
    let seed = rng.gen::<u64>();
    for d in fibonacci_sphere(n) {
        let bump = 1.0 + 0.18 * fbm3(seed, scale(d, 2.5), 3);
        let local = [
            d[0] * radii[0] * bump,
            d[1] * radii[1] * bump,
            d[2] * radii[2] * bump,
        ];
        let p = [
            centre[0] + cy * local[0] - sy * local[1],
            centre[1] + sy * local[0] + cy * local[1],
            centre[2] + local[2],
        ];
        if p[2] < t.height(p[0], p[1]) - 0.03 {
            continue; // buried
        }
        let nl = normalize([d[0] / radii[0], d[1] / radii[1], d[2] / radii[2]]);
        let nrm = [cy * nl[0] - sy * nl[1], sy * nl[0] + cy * nl[1], nl[2]];
        let f = frame_from_z(nrm, [0.0, 0.0, 1.0]);
        let speck = value2(seed, p[0] * 9.0, p[1] * 9.0 + p[2] * 9.0);
        let mut c = tint(colour, 0.85 + 0.25 * speck);
        if let Some(a) = algae.filter(|_| nrm[2] > 0.55) {
            c = mix(
                c,
                a,
                ((nrm[2] - 0.55) * 1.6).min(0.6) * (0.5 + 0.5 * speck.abs()),
            );
        }
        let s = spacing * rng.gen_range(0.7..0.95);
        b.push(p, [s, s, spacing * 0.2], &f, 0.98, shade(c, nrm, 0.4));
    }
}

/// A branching (staghorn-like) coral colony: recursive tapered branches, each a tube of surface
/// discs with a cap at the tips. Discs rather than one blob per step: a blob's soft falloff makes
/// half of a thin branch semi-transparent, so its depth and colour would mix with the reef behind
/// it differently from every viewpoint; a tube of opaque discs is a surface, as a coral is.
fn branching_coral(b: &mut Builder, base: V3, colour: V3, rng: &mut ChaCha8Rng) {
    let mut stack = vec![(base, [0.0, 0.0, 1.0], 0.045f64, 0usize)];
    let tip = tint(colour, 1.25);
    while let Some((start, dir, radius, level)) = stack.pop() {
        let len = rng.gen_range(0.12..0.26) * (1.0 - 0.12 * level as f64);
        let spacing = (radius * 0.7).max(0.016);
        let rings = ((len / spacing).ceil() as usize).max(2);
        let around = ((std::f64::consts::TAU * radius / spacing).ceil() as usize).max(6);
        let f = frame_from_z(dir, [1.0, 0.0, 0.0]);
        for r in 0..rings {
            let u = (r as f64 + 0.5) / rings as f64;
            let c = mix(colour, tip, (level as f64 + u) / 5.0);
            let axis = add(start, scale(dir, len * u));
            for k in 0..around {
                let a = std::f64::consts::TAU * (k as f64 + 0.5 * (r % 2) as f64) / around as f64;
                let nrm = add(scale(f[0], a.cos()), scale(f[1], a.sin()));
                let p = add(axis, scale(nrm, radius));
                let disc = frame_from_z(nrm, dir);
                b.push(
                    p,
                    [spacing * 0.8, spacing * 0.8, spacing * 0.25],
                    &disc,
                    0.97,
                    shade(c, nrm, 0.6),
                );
            }
        }
        let end = add(start, scale(dir, len));
        if level < 4 {
            let kids = rng.gen_range(2..=3);
            for _ in 0..kids {
                let tilt: f64 = rng.gen_range(0.25..0.7);
                let az = rng.gen_range(0.0..std::f64::consts::TAU);
                let side = normalize([az.cos(), az.sin(), 0.0]);
                let nd = normalize(add(scale(dir, tilt.cos()), scale(side, tilt.sin())));
                let nd = normalize(add(nd, [0.0, 0.0, 0.25]));
                stack.push((end, nd, radius * 0.8, level + 1));
            }
        } else {
            b.push(
                end,
                [radius, radius, radius * 0.3],
                &f,
                0.97,
                shade(tip, dir, 0.6),
            );
        }
    }
}

/// A brain / mound coral: a ridged hemisphere.
fn mound_coral(b: &mut Builder, base: V3, radius: f64, colour: V3, seed: u64) {
    let spacing = 0.04;
    let n = ((4.0 * std::f64::consts::PI * radius * radius) / (spacing * spacing)) as usize;
    for d in fibonacci_sphere(n.max(40)) {
        if d[2] < -0.1 {
            continue;
        }
        let p = add(base, [d[0] * radius, d[1] * radius, d[2] * radius * 0.75]);
        let ridge = (fbm3(seed, scale(d, 3.0), 2) * 18.0).sin();
        let c = tint(colour, 0.75 + 0.2 * ridge);
        let f = frame_from_z(d, [0.0, 0.0, 1.0]);
        b.push(
            p,
            [spacing * 0.8, spacing * 0.8, spacing * 0.3],
            &f,
            0.97,
            shade(c, d, 0.5),
        );
    }
}

/// A tube / barrel sponge: a vertical open cylinder.
fn sponge(b: &mut Builder, base: V3, height: f64, radius: f64, colour: V3) {
    let spacing = 0.035;
    let rings = (height / spacing).ceil() as usize;
    let around = ((std::f64::consts::TAU * radius) / spacing).ceil() as usize;
    for r in 0..rings {
        let z = (r as f64 + 0.5) * spacing;
        let rad = radius * (1.0 + 0.25 * (z / height));
        for k in 0..around.max(6) {
            let a =
                std::f64::consts::TAU * (k as f64 + 0.5 * (r % 2) as f64) / around.max(6) as f64;
            let nrm = [a.cos(), a.sin(), 0.0];
            let p = add(base, [rad * nrm[0], rad * nrm[1], z]);
            let f = frame_from_z(nrm, [0.0, 0.0, 1.0]);
            let c = tint(colour, 0.8 + 0.2 * (z / height));
            b.push(
                p,
                [spacing * 0.8, spacing * 0.8, spacing * 0.3],
                &f,
                0.96,
                shade(c, nrm, 0.55),
            );
        }
    }
}
