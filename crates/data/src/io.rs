//! Image and tensor files of the dataset format: 8-bit RGB PNG / JPEG, 8-bit mask PNG, 16-bit depth
//! PNG and float32 safetensors. Every write is atomic (temporary file, then rename) and every read
//! error names the file.

use crate::error::{DataError, Result};
use std::path::Path;

/// An RGB image, `data: [H, W, 3]` row-major, values in `[0, 1]`.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl RgbImage {
    /// Quantised 8-bit values, `[H, W, 3]`.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&v| quantize_u8(v)).collect()
    }
    /// The image from 8-bit values `[H, W, 3]`.
    pub fn from_u8(width: usize, height: usize, px: &[u8]) -> Self {
        RgbImage {
            width,
            height,
            data: px.iter().map(|&v| v as f32 / 255.0).collect(),
        }
    }
}

/// The 8-bit code of a value in `[0, 1]` (clamped, rounded to nearest).
pub fn quantize_u8(v: f32) -> u8 {
    if v.is_nan() {
        return 0;
    }
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Writes `bytes` atomically, mapping the error to this crate's.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
    }
    nemosplat_splat::atomic_write::write_atomic(path, bytes).map_err(|e| match e {
        nemosplat_splat::SplatError::Io { path, source } => DataError::Io { path, source },
        other => DataError::Invalid(other.to_string()),
    })
}

/// PNG bytes of `img`, with the `png` crate's fast deflate (fdeflate) and adaptive filtering:
/// chosen for speed (`reconstruct` writes a dozen images a frame). It is what `image` 0.25
/// uses by default; it is named here so that an upgrade cannot silently change it.
fn encode(img: image::DynamicImage, path: &Path) -> Result<Vec<u8>> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut out = Vec::new();
    let enc = PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive);
    img.write_with_encoder(enc)
        .map_err(|e| DataError::format(path, format!("PNG encoding failed: {e}")))?;
    Ok(out)
}

fn check_len(path: &Path, what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(DataError::format(
            path,
            format!("{what}: expected {want} values, got {got}"),
        ));
    }
    Ok(())
}

/// PNG bytes of an 8-bit RGB image from `rgb: [H, W, 3]` in `[0, 1]`.
pub fn encode_rgb_png(rgb: &[f32], width: usize, height: usize) -> Result<Vec<u8>> {
    let p = Path::new("<rgb>");
    check_len(p, "rgb", rgb.len(), 3 * width * height)?;
    let px: Vec<u8> = rgb.iter().map(|&v| quantize_u8(v)).collect();
    encode_rgb8_png(&px, width, height)
}

/// PNG bytes of 8-bit RGB values `[H, W, 3]`.
pub fn encode_rgb8_png(px: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    let p = Path::new("<rgb8>");
    check_len(p, "rgb8", px.len(), 3 * width * height)?;
    let img = image::RgbImage::from_raw(width as u32, height as u32, px.to_vec())
        .ok_or_else(|| DataError::Invalid("rgb buffer size".into()))?;
    encode(image::DynamicImage::ImageRgb8(img), p)
}

/// Writes `rgb: [H, W, 3]` as an 8-bit PNG.
pub fn write_rgb_png(path: &Path, rgb: &[f32], width: usize, height: usize) -> Result<()> {
    write_atomic(path, &encode_rgb_png(rgb, width, height)?)
}

/// Reads a PNG or JPEG (any colour type) as RGB in `[0, 1]`. The format comes from the
/// content (a JPEG named `.png` is read as the JPEG it is), the size is checked against the
/// decoder's memory limit before the pixels are allocated.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let (w, h, rgb) = read_rgb8(path)?;
    Ok(RgbImage::from_u8(w, h, &rgb))
}

/// The same image as 8-bit RGB: `(width, height, [H, W, 3])`.
pub fn read_rgb8(path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let img = open_image(path)?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok((w, h, img.into_raw()))
}

fn open_image(path: &Path) -> Result<image::DynamicImage> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    // The header's size is checked before the pixels are allocated: it may lie.
    let (w, h) = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| DataError::format(path, format!("cannot read image header: {e}")))?
        .into_dimensions()
        .map_err(|e| DataError::format(path, format!("cannot decode image: {e}")))?;
    crate::format::check_image_size(path, w as usize, h as usize)?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| DataError::format(path, format!("cannot decode image: {e}")))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(DataError::format(path, "image has no pixels"));
    }
    Ok(img)
}

/// A single-channel 8-bit image, `data: [H, W]`.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// Writes `values: [H, W]` as an 8-bit grey PNG (masks: 0 / 255; class maps: class index).
pub fn write_gray_png(path: &Path, values: &[u8], width: usize, height: usize) -> Result<()> {
    check_len(path, "mask", values.len(), width * height)?;
    let img = image::GrayImage::from_raw(width as u32, height as u32, values.to_vec())
        .ok_or_else(|| DataError::Invalid("mask buffer size".into()))?;
    write_atomic(path, &encode(image::DynamicImage::ImageLuma8(img), path)?)
}

/// Reads an 8-bit grey PNG (a colour PNG is refused: masks must be single-channel).
pub fn read_gray_png(path: &Path) -> Result<GrayImage> {
    match open_image(path)? {
        image::DynamicImage::ImageLuma8(img) => Ok(GrayImage {
            width: img.width() as usize,
            height: img.height() as usize,
            data: img.into_raw(),
        }),
        other => Err(DataError::format(
            path,
            format!(
                "expected an 8-bit single-channel PNG, found {:?}",
                other.color()
            ),
        )),
    }
}

/// Writes `depth: [H, W]` as a 16-bit PNG of `round(depth / metres_per_unit)`; pixels that are
/// not finite or `<= 0` (no surface) are written as 0, values beyond the range as 65535.
pub fn write_depth_png(
    path: &Path,
    depth: &[f32],
    width: usize,
    height: usize,
    metres_per_unit: f64,
) -> Result<()> {
    check_len(path, "depth", depth.len(), width * height)?;
    let px: Vec<u16> = depth
        .iter()
        .map(|&d| {
            if !(d.is_finite() && d > 0.0) {
                0
            } else {
                (d as f64 / metres_per_unit).round().clamp(1.0, 65535.0) as u16
            }
        })
        .collect();
    let img: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(width as u32, height as u32, px)
            .ok_or_else(|| DataError::Invalid("depth buffer size".into()))?;
    write_atomic(path, &encode(image::DynamicImage::ImageLuma16(img), path)?)
}

/// Reads a 16-bit depth PNG as metres (`value * metres_per_unit`); 0 (no surface) becomes NaN.
pub fn read_depth_png(path: &Path, metres_per_unit: f64) -> Result<(usize, usize, Vec<f32>)> {
    match open_image(path)? {
        image::DynamicImage::ImageLuma16(img) => Ok((
            img.width() as usize,
            img.height() as usize,
            img.as_raw()
                .iter()
                .map(|&v| {
                    if v == 0 {
                        f32::NAN
                    } else {
                        (v as f64 * metres_per_unit) as f32
                    }
                })
                .collect(),
        )),
        other => Err(DataError::format(
            path,
            format!(
                "expected a 16-bit grey depth PNG, found {:?}",
                other.color()
            ),
        )),
    }
}

/// A named float32 tensor: `(name, shape, values)`.
pub type NamedTensor<'a> = (&'a str, Vec<usize>, &'a [f32]);

/// Writes float32 tensors to a safetensors file.
pub fn write_f32_safetensors(path: &Path, tensors: &[NamedTensor<'_>]) -> Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    let bufs: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::with_capacity(tensors.len());
    for ((name, shape, v), b) in tensors.iter().zip(&bufs) {
        check_len(path, name, v.len(), shape.iter().product())?;
        let view = TensorView::new(Dtype::F32, shape.clone(), b)
            .map_err(|e| DataError::format(path, format!("tensor `{name}`: {e}")))?;
        views.push((*name, view));
    }
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| DataError::format(path, format!("safetensors encoding: {e}")))?;
    write_atomic(path, &bytes)
}

/// Reads the float32 tensor `name` of a safetensors file, checking its shape against `shape`.
pub fn read_f32_tensor(path: &Path, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| DataError::format(path, format!("not a safetensors file: {e}")))?;
    let t = st
        .tensor(name)
        .map_err(|_| DataError::format(path, format!("no tensor named `{name}`")))?;
    if t.dtype() != safetensors::Dtype::F32 {
        return Err(DataError::format(
            path,
            format!("tensor `{name}` is {:?}, expected F32", t.dtype()),
        ));
    }
    if t.shape() != shape {
        return Err(DataError::format(
            path,
            format!(
                "tensor `{name}` has shape {:?}, expected {shape:?}",
                t.shape()
            ),
        ));
    }
    Ok(t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = !0u32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0xEDB8_8320
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    /// A PNG whose header claims 100000 x 100000 pixels (its data is one pixel's) is refused
    /// from the header, naming the file, before 30 GB are asked for.
    #[test]
    fn an_image_header_claiming_a_huge_size_is_refused_before_decoding(
    ) -> std::result::Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("huge.png");
        write_rgb_png(&path, &[0.5, 0.5, 0.5], 1, 1)?;
        let mut bytes = std::fs::read(&path)?;
        // Signature (8), IHDR length (4), "IHDR" (4), width, height; the CRC covers type + data.
        bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        std::fs::write(&path, &bytes)?;
        let e = read_rgb8(&path).expect_err("a lying header").to_string();
        assert!(e.contains("huge.png") && e.contains("100000x100000"), "{e}");
        Ok(())
    }
}
