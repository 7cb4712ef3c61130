//! Frame sources: image folders in natural order, COLMAP scenes, and video decoded by the system
//! ffmpeg (lossless FFV1 compared exactly, H.264 with B-frames by count and PSNR).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_data::input::{natural_cmp, Frame};
use nemosplat_data::io::{write_rgb_png, RgbImage};
use nemosplat_data::{FrameSelect, Input};
use std::path::Path;
use std::process::Command;

const W: usize = 64;
const H: usize = 48;

/// A moving gradient with a bright square, different in every frame, on the 8-bit grid.
fn frame(i: usize) -> Vec<f32> {
    frame_f(i)
        .iter()
        .map(|&v| (v * 255.0).round() / 255.0)
        .collect()
}

/// Largest absolute difference (reported instead of whole images).
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "image sizes differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn frame_f(i: usize) -> Vec<f32> {
    let mut v = vec![0f32; 3 * W * H];
    for y in 0..H {
        for x in 0..W {
            let p = 3 * (y * W + x);
            v[p] = ((x + 3 * i) % W) as f32 / W as f32;
            v[p + 1] = y as f32 / H as f32;
            v[p + 2] = 0.5;
            let (sx, sy) = (5 + 4 * i, 10 + i);
            if (sx..sx + 10).contains(&x) && (sy..sy + 10).contains(&y) {
                v[p..p + 3].copy_from_slice(&[1.0, 1.0, 1.0]);
            }
        }
    }
    v
}

fn collect(input: &Input, select: FrameSelect) -> Vec<Frame> {
    let mut out = Vec::new();
    input
        .for_each_frame(select, |f| {
            out.push(f);
            Ok::<(), nemosplat_data::DataError>(())
        })
        .unwrap();
    out
}

#[test]
fn image_folder_in_natural_order_with_stride_and_limit() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let names = ["f10.png", "f2.PNG", "f1.jpg", "f0.png"];
    for (i, n) in names.iter().enumerate() {
        let rgb = frame(i);
        if n.ends_with(".jpg") {
            let px = RgbImage {
                width: W,
                height: H,
                data: rgb,
            }
            .to_u8();
            image::RgbImage::from_raw(W as u32, H as u32, px)
                .unwrap()
                .save(d.join(n))
                .unwrap();
        } else {
            write_rgb_png(&d.join(n), &rgb, W, H).unwrap();
        }
    }
    std::fs::write(d.join("notes.txt"), "not an image").unwrap();
    let input = Input::open(d).unwrap();
    let all = collect(&input, FrameSelect::default());
    let order: Vec<&str> = all.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(
        order,
        ["f0", "f1", "f2", "f10"],
        "natural order, other files skipped"
    );
    assert_eq!(
        max_diff(&all[0].rgb.data, &frame(3)),
        0.0,
        "PNG decoded exactly"
    );
    let some = collect(
        &input,
        FrameSelect {
            stride: 2,
            max_frames: Some(1),
        },
    );
    assert_eq!(some.len(), 1, "max_frames");
    assert_eq!(some[0].name, "f0", "stride starts at the first frame");
    assert!(
        natural_cmp("a02", "a2").is_gt() && natural_cmp("a9", "a10").is_lt(),
        "natural_cmp"
    );
    // A frame of another size is refused, naming both files.
    write_rgb_png(&d.join("f11.png"), &vec![0.0; 3 * 8 * 8], 8, 8).unwrap();
    let input = Input::open(d).unwrap();
    let e = input
        .for_each_frame(FrameSelect::default(), |_| {
            Ok::<(), nemosplat_data::DataError>(())
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("f11.png") && e.contains("one size"), "{e}");
    // An empty folder, a missing path.
    let empty = tempfile::tempdir().unwrap();
    let e = Input::open(empty.path()).unwrap_err().to_string();
    assert!(e.contains("no images"), "{e}");
    let e = Input::open(&d.join("missing")).unwrap_err().to_string();
    assert!(e.contains("missing") && e.contains("no such file"), "{e}");
}

#[test]
fn colmap_scene_folder_gets_its_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    std::fs::create_dir_all(d.join("images")).unwrap();
    std::fs::create_dir_all(d.join("sparse/0")).unwrap();
    for i in 0..2 {
        write_rgb_png(&d.join(format!("images/{i}.png")), &frame(i), W, H).unwrap();
    }
    std::fs::write(
        d.join("sparse/0/cameras.txt"),
        "1 PINHOLE 64 48 50 50 32 24\n",
    )
    .unwrap();
    std::fs::write(
        d.join("sparse/0/images.txt"),
        "1 1 0 0 0 0 0 0 1 0.png\n\n2 1 0 0 0 1 0 0 1 1.png\n\n",
    )
    .unwrap();
    match Input::open(d).unwrap() {
        Input::Images { files, colmap, .. } => {
            assert_eq!(files.len(), 2, "images/ listed");
            let m = colmap.expect("COLMAP model found in sparse/0");
            assert_eq!(m.images[1].cam_from_world[0][3], 1.0, "pose read");
        }
        other => panic!("expected an image folder, got {other:?}"),
    }
}

/// Encodes the PNG sequence `pattern` at 25 fps with `codec` arguments into `out`.
fn ffmpeg(pattern: &str, codec: &[&str], out: &Path) {
    let st = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-framerate", "25", "-i", pattern])
        .args(codec)
        .arg(out)
        .status()
        .expect("the system ffmpeg is needed (Debian package ffmpeg; scripts/test.sh installs it)");
    assert!(st.success(), "ffmpeg failed to encode {}", out.display());
}

#[test]
fn video_is_decoded_by_the_system_ffmpeg() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let n = 12;
    for i in 0..n {
        write_rgb_png(&d.join(format!("src_{i:03}.png")), &frame(i), W, H).unwrap();
    }
    let pattern = d.join("src_%03d.png");
    let pat = pattern.to_str().unwrap();
    // Lossless: every frame exact.
    let ffv1 = d.join("lossless.mkv");
    ffmpeg(pat, &["-c:v", "ffv1", "-pix_fmt", "bgr0"], &ffv1);
    let input = Input::open(&ffv1).unwrap();
    let Input::Video(info) = &input else {
        panic!("a file is a video")
    };
    assert_eq!((info.width, info.height), (W, H), "size from ffprobe");
    assert!((info.fps - 25.0).abs() < 1e-9, "fps {}", info.fps);
    let frames = collect(&input, FrameSelect::default());
    assert_eq!(frames.len(), n, "every frame decoded");
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(
            max_diff(&f.rgb.data, &frame(i)),
            0.0,
            "lossless frame {i} exact"
        );
        assert!((f.stamp - i as f64 / 25.0).abs() < 1e-12, "stamp");
    }
    let some = collect(
        &input,
        FrameSelect {
            stride: 3,
            max_frames: Some(3),
        },
    );
    let idx: Vec<usize> = some.iter().map(|f| f.index).collect();
    assert_eq!(idx, [0, 3, 6], "stride and limit on video");
    // H.264 with B-frames: the frame count and order survive, the pixels are close.
    let h264 = d.join("bframes.mp4");
    let x264 = [
        "-c:v", "libx264", "-bf", "3", "-g", "6", "-crf", "12", "-pix_fmt", "yuv444p",
    ];
    ffmpeg(pat, &x264, &h264);
    let frames = collect(&Input::open(&h264).unwrap(), FrameSelect::default());
    assert_eq!(frames.len(), n, "B-frame stream: every frame");
    for (i, f) in frames.iter().enumerate() {
        let want = frame(i);
        let mse = f
            .rgb
            .data
            .iter()
            .zip(&want)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            / want.len() as f64;
        let psnr = -10.0 * mse.log10();
        assert!(psnr > 30.0, "frame {i} decoded in order: PSNR {psnr:.1} dB");
    }
    // Not a video.
    let junk = d.join("junk.mp4");
    std::fs::write(&junk, b"definitely not a video").unwrap();
    let e = Input::open(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.mp4") && e.contains("ffprobe"), "{e}");
}

/// The real underwater images of `$NEMOSPLAT_REAL_DATA` (default `../shared/data/real`).
fn real_data() -> std::path::PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    match std::env::var_os("NEMOSPLAT_REAL_DATA") {
        Some(p) if Path::new(&p).is_absolute() => p.into(),
        Some(p) => root.join(p),
        None => root.join("../shared/data/real"),
    }
}

#[test]
fn real_footage_folder_reads_in_natural_order() {
    let dir = real_data().join("funie_gan_decoded/A");
    let input = Input::open(&dir).unwrap();
    let frames = collect(&input, FrameSelect::default());
    assert_eq!(frames.len(), 23, "the 23 FUnIE-GAN test images");
    let names: Vec<String> = frames.iter().map(|f| f.name.clone()).collect();
    let want: Vec<String> = (1..=23).map(|i| i.to_string()).collect();
    assert_eq!(names, want, "natural order 1, 2, ..., 23");
    assert!(
        frames
            .iter()
            .all(|f| (f.rgb.width, f.rgb.height) == (256, 256)),
        "256x256"
    );
    // JPEGs of the same footage decode to the same size and nearly the same pixels (the `image`
    // crate's decoder differs from libjpeg-turbo by a few levels; see the data README).
    let jpegs = collect(
        &Input::open(&real_data().join("funie_gan/A")).unwrap(),
        FrameSelect::default(),
    );
    assert_eq!(jpegs.len(), 23, "JPEG folder");
    let d = max_diff(&jpegs[0].rgb.data, &frames[0].rgb.data);
    assert!(
        d > 0.0 && d <= 12.0 / 255.0,
        "JPEG decode within a few levels: {d}"
    );
}
