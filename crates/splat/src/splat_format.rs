//! The antimatter15 `.splat` format: headerless 32-byte records (position f32x3, linear scale f32x3,
//! RGBA u8x4, quaternion w,x,y,z u8x4), written by the rules of antimatter15/splat `convert.py`
//! (`shared/fixtures/ply/README.md`). It has no SH beyond the DC colour and quantises colour,
//! opacity and rotation to 8 bits.

use crate::atomic_write::write_atomic;
use crate::error::{Result, SplatError};
use crate::gaussians::{sigmoid, Gaussians};
use std::path::Path;

/// SH DC basis constant.
pub const SH_C0: f64 = 0.28209479177387814;
/// Bytes per record.
pub const RECORD_BYTES: usize = 32;

/// One decoded `.splat` record, exactly as stored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplatRecord {
    pub position: [f32; 3],
    pub scale: [f32; 3],
    pub rgba: [u8; 4],
    pub rot_wxyz: [u8; 4],
}

impl SplatRecord {
    /// Quaternion as the viewer decodes it: (byte - 128) / 128, not normalised.
    pub fn quat_decoded(&self) -> [f32; 4] {
        self.rot_wxyz.map(|b| (b as f32 - 128.0) / 128.0)
    }
}

/// Parses `.splat` bytes into records; `path` is only used in error messages.
pub fn parse_splat_records(path: &Path, bytes: &[u8]) -> Result<Vec<SplatRecord>> {
    if !bytes.len().is_multiple_of(RECORD_BYTES) {
        return Err(SplatError::file(
            path,
            format!(
                "truncated or not a .splat file: {} bytes is not a multiple of the {RECORD_BYTES}-byte record \
                 (record {} is cut inside its {})",
                bytes.len(),
                bytes.len() / RECORD_BYTES,
                match bytes.len() % RECORD_BYTES {
                    0..=11 => "position",
                    12..=23 => "scale",
                    24..=27 => "rgba",
                    _ => "rotation",
                }
            ),
        ));
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let mut out = Vec::with_capacity(bytes.len() / RECORD_BYTES);
    for (i, r) in bytes.chunks_exact(RECORD_BYTES).enumerate() {
        let rec = SplatRecord {
            position: [f(&r[0..]), f(&r[4..]), f(&r[8..])],
            scale: [f(&r[12..]), f(&r[16..]), f(&r[20..])],
            rgba: [r[24], r[25], r[26], r[27]],
            rot_wxyz: [r[28], r[29], r[30], r[31]],
        };
        if rec
            .position
            .iter()
            .chain(rec.scale.iter())
            .any(|v| !v.is_finite())
        {
            return Err(SplatError::file(
                path,
                format!("record {i}: position or scale is not finite"),
            ));
        }
        if rec.scale.iter().any(|&s| s <= 0.0) {
            return Err(SplatError::file(
                path,
                format!("record {i}: scale must be positive"),
            ));
        }
        out.push(rec);
    }
    Ok(out)
}

/// Converts records to Gaussians (SH degree 0). Opacity 0 and 1 are mapped to logits of +-16.6,
/// which are 0 and 1 in float32 after the sigmoid's rounding up to 1e-7.
pub fn records_to_gaussians(recs: &[SplatRecord]) -> Gaussians<f32> {
    let mut g = Gaussians::empty(0);
    for r in recs {
        g.means.extend_from_slice(&r.position);
        g.log_scales.extend(r.scale.iter().map(|s| s.ln()));
        let q = r.quat_decoded();
        // An all-128 quaternion decodes to zero; use the identity rotation for it.
        if q.iter().all(|&v| v == 0.0) {
            g.quats_wxyz.extend_from_slice(&[1.0, 0.0, 0.0, 0.0]);
        } else {
            g.quats_wxyz.extend_from_slice(&q);
        }
        let a = (r.rgba[3] as f64 / 255.0).clamp(6e-8, 1.0 - 6e-8);
        g.opacity_logits.push((a / (1.0 - a)).ln() as f32);
        for c in 0..3 {
            g.sh.push(((r.rgba[c] as f64 / 255.0 - 0.5) / SH_C0) as f32);
        }
    }
    g
}

/// Reads a `.splat` file as Gaussians (SH degree 0).
pub fn read_splat(path: &Path) -> Result<Gaussians<f32>> {
    let bytes = std::fs::read(path).map_err(|source| SplatError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(records_to_gaussians(&parse_splat_records(path, &bytes)?))
}

fn quant(v: f64) -> u8 {
    v.clamp(0.0, 255.0).trunc() as u8
}

/// Builds records following convert.py: sorted by descending exp(sum of log scales) * sigmoid(opacity)
/// (float32, stable), colour and opacity truncated to bytes, quaternion normalised then
/// `trunc(clip(q * 128 + 128, 0, 255))`. Higher SH bands are dropped.
pub fn gaussians_to_records(g: &Gaussians<f32>) -> Result<Vec<SplatRecord>> {
    g.validate()?;
    let k = g.num_coeffs();
    let n = g.len();
    let key: Vec<f32> = (0..n)
        .map(|i| {
            let s = g.log_scales[3 * i] + g.log_scales[3 * i + 1] + g.log_scales[3 * i + 2];
            -s.exp() / (1.0 + (-g.opacity_logits[i]).exp())
        })
        .collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| {
        key[a]
            .partial_cmp(&key[b])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    Ok(order
        .into_iter()
        .map(|i| {
            let q = &g.quats_wxyz[4 * i..4 * i + 4];
            let qn = q
                .iter()
                .map(|v| (*v as f64) * (*v as f64))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            let mut rgba = [0u8; 4];
            for c in 0..3 {
                rgba[c] = quant(255.0 * (0.5 + SH_C0 * g.sh[i * k * 3 + c] as f64));
            }
            rgba[3] = quant(255.0 * sigmoid(g.opacity_logits[i] as f64));
            SplatRecord {
                position: [g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2]],
                scale: [
                    g.log_scales[3 * i].exp(),
                    g.log_scales[3 * i + 1].exp(),
                    g.log_scales[3 * i + 2].exp(),
                ],
                rgba,
                rot_wxyz: [0, 1, 2, 3].map(|j| quant(q[j] as f64 / qn * 128.0 + 128.0)),
            }
        })
        .collect())
}

/// Encodes records to bytes.
pub fn encode_splat(recs: &[SplatRecord]) -> Vec<u8> {
    let mut out = Vec::with_capacity(recs.len() * RECORD_BYTES);
    for r in recs {
        for v in r.position.iter().chain(r.scale.iter()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&r.rgba);
        out.extend_from_slice(&r.rot_wxyz);
    }
    out
}

/// Writes Gaussians as a `.splat` file, atomically.
pub fn write_splat(path: &Path, g: &Gaussians<f32>) -> Result<()> {
    let recs = gaussians_to_records(g).map_err(|e| SplatError::file(path, e.to_string()))?;
    write_atomic(path, &encode_splat(&recs))
}
