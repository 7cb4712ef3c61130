//! Niantic's `.spz` compressed Gaussian format, **version 3** (the gzip single-stream layout
//! of nianticlabs/spz `load-spz.cc`, MIT; what Spark, SuperSplat and the reference loader
//! read): a gzip of a 16-byte little-endian header (magic `NGSP` = 0x5053474e, version, point
//! count, SH degree, fractional bits, flags, a reserved byte) followed by each attribute for
//! every Gaussian in turn:
//!
//! - positions: three signed 24-bit fixed-point numbers (12 fractional bits: +-2048 units at
//!   1/4096);
//! - alphas: `round(sigmoid(logit) 255)`;
//! - colours: the SH DC term, `round(dc 0.15 255 + 127.5)`;
//! - scales: `round((ln s + 10) 16)`;
//! - rotations: the smallest three components of the unit quaternion, 10 bits each (a sign and
//!   9 bits of magnitude over `sqrt(1/2)`), the largest's index in the top two bits;
//! - harmonics above the DC: a byte each, `round(v 128) + 128` on buckets of 8 (degree 1) or 16
//!   (higher), coefficient-major with the colour channel inner.
//!
//! SPZ stores RUB axes (x right, y up, z back); our Gaussians, like the INRIA PLY, are RDF
//! (OpenCV: y down, z forward): writing flips y and z of positions and rotations and the sign
//! of every harmonic odd in (y, z), reading flips them back, as the reference converts. Version 4
//! (ZSTD streams) is not written or read. Lossy: positions to 1/4096, colours and opacities to
//! a byte, log-scales to 1/16; a scene taken PLY -> .spz -> PLY renders within the 35 dB the
//! tests hold it to.

use crate::atomic_write::write_atomic;
use crate::error::{Result, SplatError};
use crate::gaussians::{num_sh_coeffs, Gaussians};
use crate::sh::eval_bases;
use std::io::{Read, Write};
use std::path::Path;

const MAGIC: u32 = 0x5053_474e;
/// The version written and the versions read.
pub const SPZ_VERSION: u32 = 3;
const FRACTIONAL_BITS: u8 = 12;
const COLOR_SCALE: f32 = 0.15;
const HEADER: usize = 16;
/// A decompressed `.spz` is at most this many times its file (the packed attributes compress
/// by 2-4x; a gzip bomb by up to 1032x).
const MAX_GZIP_RATIO: u64 = 64;

/// Bytes per Gaussian of the packed attributes at SH degree `d`.
fn bytes_per_point(degree: usize) -> usize {
    9 + 1 + 3 + 3 + 4 + 3 * (num_sh_coeffs(degree) - 1)
}

/// The sign each real SH basis function takes when y and z flip (RDF <-> RUB), `[K]` with the
/// DC first; from the basis itself at a generic direction, so it holds for every degree.
fn axis_flips(degree: usize) -> Vec<f32> {
    let (x, y, z) = (0.48f64, 0.61, 0.63);
    let (mut a, mut b) = ([0f64; 25], [0f64; 25]);
    eval_bases(degree, x, y, z, &mut a);
    eval_bases(degree, x, -y, -z, &mut b);
    (0..num_sh_coeffs(degree))
        .map(|k| if a[k] * b[k] < 0.0 { -1.0 } else { 1.0 })
        .collect()
}

fn to_u8(x: f32) -> u8 {
    x.round().clamp(0.0, 255.0) as u8
}

fn quantize_sh(x: f32, bucket: i32) -> u8 {
    let q = ((x * 128.0).round() + 128.0) as i32;
    let q = (q + bucket / 2) / bucket * bucket;
    q.clamp(0, 255) as u8
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `(x, y, z, w)` unit quaternion -> the smallest-three word (`packQuaternionSmallestThree`).
fn pack_rotation(q: [f32; 4]) -> [u8; 4] {
    let n = q.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    let q = q.map(|v| v / n);
    let mut largest = 0;
    for i in 1..4 {
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    let negate = q[largest] < 0.0;
    let mut comp = largest as u32;
    for (i, &v) in q.iter().enumerate() {
        if i != largest {
            let negbit = u32::from((v < 0.0) ^ negate);
            let mag = (511.0 * (v.abs() / std::f32::consts::FRAC_1_SQRT_2) + 0.5) as u32;
            comp = (comp << 10) | (negbit << 9) | mag.min(511);
        }
    }
    comp.to_le_bytes()
}

/// The smallest-three word -> `(x, y, z, w)` (`unpackQuaternionSmallestThree`).
fn unpack_rotation(r: [u8; 4]) -> [f32; 4] {
    let mut comp = u32::from_le_bytes(r);
    let largest = (comp >> 30) as usize;
    let mut q = [0f32; 4];
    let mut sum = 0.0;
    for i in (0..4).rev() {
        if i != largest {
            let mag = comp & 511;
            let neg = (comp >> 9) & 1;
            comp >>= 10;
            let v = std::f32::consts::FRAC_1_SQRT_2 * mag as f32 / 511.0;
            q[i] = if neg == 1 { -v } else { v };
            sum += q[i] * q[i];
        }
    }
    q[largest] = (1.0 - sum).max(0.0).sqrt();
    q
}

/// The highest SH degree the format holds (the reference loader and Spark refuse more).
pub const MAX_SH_DEGREE: usize = 3;

/// The uncompressed `.spz` bytes of `g` (header and packed attributes); harmonics above
/// [`MAX_SH_DEGREE`] are dropped (our feed-forward scenes carry degree 4).
pub fn pack(g: &Gaussians<f32>) -> Result<Vec<u8>> {
    g.validate()?;
    let truncated;
    let g = if g.sh_degree > MAX_SH_DEGREE {
        truncated = g.with_sh_degree(MAX_SH_DEGREE);
        &truncated
    } else {
        g
    };
    let n = g.len();
    let degree = g.sh_degree;
    let k = num_sh_coeffs(degree);
    let count = u32::try_from(n).map_err(|_| SplatError::shape("points", "< 2^32", n))?;
    let flips = axis_flips(degree);
    let mut out = Vec::with_capacity(HEADER + n * bytes_per_point(degree));
    out.extend(MAGIC.to_le_bytes());
    out.extend(SPZ_VERSION.to_le_bytes());
    out.extend(count.to_le_bytes());
    out.extend([degree as u8, FRACTIONAL_BITS, 0, 0]);
    let scale = (1u32 << FRACTIONAL_BITS) as f32;
    let limit = (1i32 << 23) - 1;
    let axis = [1.0f32, -1.0, -1.0];
    for (i, p) in g.means.chunks_exact(3).enumerate() {
        for a in 0..3 {
            let fixed = (p[a] * axis[a] * scale).round();
            if fixed.is_nan() || fixed.abs() > limit as f32 {
                return Err(SplatError::Shape(crate::ShapeError::new(
                    "means",
                    format!("coordinates within +-{} for .spz", limit as f32 / scale),
                    format!("{} at Gaussian {i}", p[a]),
                )));
            }
            out.extend(&(fixed as i32).to_le_bytes()[..3]);
        }
    }
    out.extend(g.opacity_logits.iter().map(|&o| to_u8(sigmoid(o) * 255.0)));
    for s in g.sh.chunks_exact(3 * k) {
        out.extend(
            s[..3]
                .iter()
                .map(|&dc| to_u8(dc * (COLOR_SCALE * 255.0) + 0.5 * 255.0)),
        );
    }
    out.extend(g.log_scales.iter().map(|&s| to_u8((s + 10.0) * 16.0)));
    for q in g.quats_wxyz.chunks_exact(4) {
        // wxyz (RDF) -> xyzw (RUB): conjugation by diag(1, -1, -1) negates y and z.
        out.extend(pack_rotation([q[1], -q[2], -q[3], q[0]]));
    }
    for s in g.sh.chunks_exact(3 * k) {
        for (j, coef) in s.chunks_exact(3).enumerate().skip(1) {
            let bucket = if j <= 3 { 8 } else { 16 };
            out.extend(coef.iter().map(|&v| quantize_sh(v * flips[j], bucket)));
        }
    }
    Ok(out)
}

/// Gaussians of uncompressed `.spz` bytes; `name` is used in errors. Sizes come from the header
/// and are checked against the data before anything is allocated.
pub fn unpack(name: &Path, data: &[u8]) -> Result<Gaussians<f32>> {
    let bad = |m: String| SplatError::file(name, m);
    if data.len() < HEADER {
        return Err(bad(format!(
            "{} bytes: shorter than the 16-byte .spz header",
            data.len()
        )));
    }
    let word = |i: usize| u32::from_le_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
    if word(0) != MAGIC {
        return Err(bad("not an .spz file (no NGSP magic)".into()));
    }
    let version = word(4);
    if version != SPZ_VERSION {
        return Err(bad(format!(
            ".spz version {version}: this build reads version {SPZ_VERSION}"
        )));
    }
    let n = word(8) as usize;
    let degree = data[12] as usize;
    let fractional = data[13];
    // Degree 4 is beyond the format but was written by NemoSplat-rs before 2026-12-17.
    if degree > 4 {
        return Err(bad(format!("SH degree {degree} (0 to 3 are allowed)")));
    }
    if fractional > 23 {
        return Err(bad(format!("{fractional} fractional bits (at most 23)")));
    }
    if data[14] & 0x2 != 0 {
        return Err(bad("extension records are not supported".into()));
    }
    let want = n
        .checked_mul(bytes_per_point(degree))
        .and_then(|b| b.checked_add(HEADER));
    if want != Some(data.len()) {
        return Err(bad(format!(
            "the header claims {n} Gaussians of degree {degree} ({} bytes) but the data holds {}",
            want.map_or("too many".into(), |w| w.to_string()),
            data.len()
        )));
    }
    let k = num_sh_coeffs(degree);
    let flips = axis_flips(degree);
    let mut g = Gaussians::empty(degree);
    let mut at = HEADER;
    let mut take = |len: usize| {
        let s = &data[at..at + len];
        at += len;
        s
    };
    let inv = 1.0 / (1u32 << fractional) as f32;
    let axis = [1.0f32, -1.0, -1.0];
    g.means = take(9 * n)
        .chunks_exact(3)
        .enumerate()
        .map(|(i, b)| {
            let v = i32::from_le_bytes([b[0], b[1], b[2], if b[2] & 0x80 != 0 { 0xff } else { 0 }]);
            v as f32 * inv * axis[i % 3]
        })
        .collect();
    // A byte of 0 or 255 is an opacity of exactly 0 or 1: kept finite as logits.
    g.opacity_logits = take(n)
        .iter()
        .map(|&b| {
            let a = (f32::from(b) / 255.0).clamp(0.5 / 255.0, 254.5 / 255.0);
            (a / (1.0 - a)).ln()
        })
        .collect();
    let colours: Vec<f32> = take(3 * n)
        .iter()
        .map(|&b| (f32::from(b) / 255.0 - 0.5) / COLOR_SCALE)
        .collect();
    g.log_scales = take(3 * n)
        .iter()
        .map(|&b| f32::from(b) / 16.0 - 10.0)
        .collect();
    for r in take(4 * n).chunks_exact(4) {
        let [x, y, z, w] = unpack_rotation([r[0], r[1], r[2], r[3]]);
        g.quats_wxyz.extend([w, x, -y, -z]);
    }
    let rest = take(3 * (k - 1) * n);
    g.sh = Vec::with_capacity(3 * k * n);
    for i in 0..n {
        g.sh.extend_from_slice(&colours[3 * i..3 * i + 3]);
        for j in 1..k {
            for c in 0..3 {
                let b = rest[3 * (k - 1) * i + 3 * (j - 1) + c];
                g.sh.push((f32::from(b) - 128.0) / 128.0 * flips[j]);
            }
        }
    }
    g.validate().map_err(|e| bad(e.to_string()))?;
    Ok(g)
}

/// Writes `g` as a version-3 `.spz` (gzip), to a temporary file renamed into place.
pub fn write_spz(path: &Path, g: &Gaussians<f32>) -> Result<()> {
    let raw = pack(g)?;
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(&raw)
        .and_then(|_| enc.finish())
        .map_err(|source| SplatError::Io {
            path: path.to_path_buf(),
            source,
        })
        .and_then(|bytes| write_atomic(path, &bytes))
}

/// Reads a version-3 `.spz`; the decompressed size is bounded by the file's before it is read.
pub fn read_spz(path: &Path) -> Result<Gaussians<f32>> {
    let file = std::fs::File::open(path).map_err(|source| SplatError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let compressed = file
        .metadata()
        .map_err(|source| SplatError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    let limit = compressed.saturating_mul(MAX_GZIP_RATIO).max(1 << 16);
    let mut data = Vec::new();
    flate2::read::GzDecoder::new(std::io::BufReader::new(file))
        .take(limit + 1)
        .read_to_end(&mut data)
        .map_err(|e| SplatError::file(path, format!("not a gzip-compressed .spz: {e}")))?;
    if data.len() as u64 > limit {
        return Err(SplatError::file(
            path,
            format!("decompresses to more than {MAX_GZIP_RATIO} times its size: not an .spz"),
        ));
    }
    unpack(path, &data)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Degree 4 is beyond the format: it is written as degree 3, the first 16 coefficients kept.
    #[test]
    fn degree_four_is_written_as_degree_three() {
        let mut g = Gaussians::<f32>::empty(4);
        let k = num_sh_coeffs(4);
        for i in 0..5 {
            g.means.extend([0.1 * i as f32, 0.2, 1.0]);
            g.quats_wxyz.extend([1.0, 0.0, 0.0, 0.0]);
            g.log_scales.extend([-3.0; 3]);
            g.opacity_logits.push(0.5);
            g.sh.extend((0..3 * k).map(|j| 0.01 * ((j + i) % 7) as f32));
        }
        let bytes = pack(&g).unwrap_or_else(|e| panic!("pack: {e}"));
        assert_eq!(bytes[12], 3, "the header's degree");
        let back = unpack(Path::new("t.spz"), &bytes).unwrap_or_else(|e| panic!("unpack: {e}"));
        assert_eq!(back.sh_degree, 3, "read back at degree 3");
        let want = g.with_sh_degree(3);
        // The harmonics above the DC are bytes of 1/128 on buckets of 8 (degree 1) or 16
        // (degrees 2 and 3): off by at most half a bucket and half a byte, 1/16 + 1/256.
        let worst = back
            .sh
            .chunks_exact(3 * 16)
            .zip(want.sh.chunks_exact(3 * 16))
            .flat_map(|(a, b)| a[3..].iter().zip(&b[3..]).map(|(x, y)| (x - y).abs()))
            .fold(0.0f32, f32::max);
        assert!(
            worst <= 1.0 / 16.0 + 1.0 / 256.0 + 1e-6,
            "harmonics off by {worst}"
        );
    }

    #[test]
    fn rotations_survive_the_smallest_three_packing() {
        for q in [
            [0.0f32, 0.0, 0.0, 1.0],
            [0.5, -0.5, 0.5, -0.5],
            [0.9, 0.1, -0.3, 0.2],
            [-0.1, 0.95, 0.2, -0.1],
            [0.0, 0.0, -1.0, 0.0],
        ] {
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            let q = q.map(|v| v / n);
            let r = unpack_rotation(pack_rotation(q));
            let dot: f32 = (0..4).map(|i| q[i] * r[i]).sum();
            assert!(dot.abs() > 0.99999, "{q:?} -> {r:?} (|dot| {})", dot.abs());
        }
    }

    #[test]
    fn axis_flips_are_the_parity_in_y_and_z() {
        // Degree 1 is (-C y, C z, -C x): y and z flip, x does not.
        assert_eq!(axis_flips(1), vec![1.0, -1.0, -1.0, 1.0], "degree 1");
        // Degree 2: xy, yz, 3z^2 - 1, xz, x^2 - y^2.
        assert_eq!(
            &axis_flips(2)[4..],
            &[-1.0, 1.0, 1.0, -1.0, 1.0],
            "degree 2"
        );
    }
}
