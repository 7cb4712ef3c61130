//! Deterministic value noise (integer-lattice hash, smoothstep interpolation) and fractal sums of
//! it: the textures and relief of the synthetic scenes. Pure functions of the seed and position,
//! so a scene is identical on every machine and thread count.

/// A 64-bit mix of the lattice point and the seed (SplitMix64 finaliser).
fn hash(seed: u64, x: i64, y: i64, z: i64) -> u64 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 30;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^ (h >> 31)
}

fn lattice(seed: u64, x: i64, y: i64, z: i64) -> f64 {
    (hash(seed, x, y, z) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in `[-1, 1]` at a 3D point (lattice spacing 1).
pub fn value3(seed: u64, p: [f64; 3]) -> f64 {
    let f = [p[0].floor(), p[1].floor(), p[2].floor()];
    let i = [f[0] as i64, f[1] as i64, f[2] as i64];
    let t = [
        smooth(p[0] - f[0]),
        smooth(p[1] - f[1]),
        smooth(p[2] - f[2]),
    ];
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { t[0] } else { 1.0 - t[0] })
                    * (if dy == 1 { t[1] } else { 1.0 - t[1] })
                    * (if dz == 1 { t[2] } else { 1.0 - t[2] });
                acc += w * lattice(seed, i[0] + dx, i[1] + dy, i[2] + dz);
            }
        }
    }
    acc
}

/// Value noise in `[-1, 1]` at a 2D point.
pub fn value2(seed: u64, x: f64, y: f64) -> f64 {
    value3(seed, [x, y, 0.5])
}

/// Fractal sum of `octaves` octaves (lacunarity 2, gain 0.5), normalised to `[-1, 1]`.
pub fn fbm2(seed: u64, x: f64, y: f64, octaves: u32) -> f64 {
    let (mut a, mut f, mut sum, mut norm) = (1.0, 1.0, 0.0, 0.0);
    for o in 0..octaves {
        sum += a * value2(seed.wrapping_add(o as u64 * 7919), x * f, y * f);
        norm += a;
        a *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// 3D fractal sum, normalised to `[-1, 1]`.
pub fn fbm3(seed: u64, p: [f64; 3], octaves: u32) -> f64 {
    let (mut a, mut f, mut sum, mut norm) = (1.0, 1.0, 0.0, 0.0);
    for o in 0..octaves {
        sum += a * value3(
            seed.wrapping_add(o as u64 * 7919),
            [p[0] * f, p[1] * f, p[2] * f],
        );
        norm += a;
        a *= 0.5;
        f *= 2.0;
    }
    sum / norm
}
