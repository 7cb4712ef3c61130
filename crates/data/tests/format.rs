//! The dataset format: round trips of every file kind, the COLMAP and TUM readers, all-or-nothing
//! writing, and clear errors on bad folders.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_data::format::{
    frame_name, DepthMeta, FrameMeta, Intrinsics, MediumMeta, META_FILE, TUM_FILE,
};
use nemosplat_data::poses::{self, read_colmap_text, Mat4};
use nemosplat_data::{Layer, MaskKind, Overwrite, Sequence, SequenceMeta, SequenceWriter};
use nemosplat_medium::Medium;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

const W: usize = 24;
const H: usize = 16;

fn pose(rng: &mut ChaCha8Rng) -> Mat4 {
    let q = [
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
    ];
    let t = [
        rng.gen_range(-3.0..3.0),
        rng.gen_range(-3.0..3.0),
        rng.gen_range(-3.0..3.0),
    ];
    poses::rigid_from_quat(q, t).unwrap()
}

struct Written {
    rgb: Vec<Vec<f32>>,
    depth: Vec<Vec<f32>>,
    dynamic: Vec<Vec<bool>>,
    classes: Vec<Vec<u8>>,
    poses: Vec<Mat4>,
    medium: Medium,
}

fn meta() -> SequenceMeta {
    let mut m = SequenceMeta::new(
        "test",
        W,
        H,
        10.0,
        Intrinsics {
            fx: 20.0,
            fy: 21.0,
            cx: 12.0,
            cy: 8.0,
        },
    );
    m.depth = Some(DepthMeta {
        png_metres_per_unit: 0.001,
        water_depth: Some(100.0),
        units: "metres".into(),
    });
    m.medium = Some(MediumMeta {
        beta_d: [0.4, 0.1, 0.05],
        beta_b: [0.2, 0.2, 0.2],
        t_min: 0.05,
        units: "1/m".into(),
    });
    m.classes = vec!["fish".into(), "turtle".into()];
    m
}

fn write_sequence(dir: &Path, frames: usize) -> Written {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut w = SequenceWriter::create(dir, meta(), Overwrite::Refuse).unwrap();
    let n = W * H;
    let mut out = Written {
        rgb: vec![],
        depth: vec![],
        dynamic: vec![],
        classes: vec![],
        poses: vec![],
        medium: Medium {
            width: W,
            height: H,
            beta_d: (0..3 * n).map(|_| rng.gen_range(0.0..1.0)).collect(),
            beta_b: (0..3 * n).map(|_| rng.gen_range(0.0..1.0)).collect(),
            b_inf: [0.1, 0.2, 0.3],
        },
    };
    for i in 0..frames {
        let name = frame_name(i);
        let rgb: Vec<f32> = (0..3 * n).map(|_| rng.gen::<u8>() as f32 / 255.0).collect();
        let depth: Vec<f32> = (0..n).map(|_| rng.gen_range(0.5..60.0)).collect();
        let dynamic: Vec<bool> = (0..n).map(|_| rng.gen_bool(0.3)).collect();
        let classes: Vec<u8> = (0..n).map(|_| rng.gen_range(0..3)).collect();
        let p = pose(&mut rng);
        w.write_rgb(Layer::Images, &name, &rgb).unwrap();
        w.write_depth(&name, &depth, None).unwrap();
        w.write_mask(MaskKind::Dynamic, &name, &dynamic).unwrap();
        w.write_class_map(&name, &classes).unwrap();
        if i == 0 {
            w.write_medium(&name, &out.medium).unwrap();
        }
        w.push_frame(
            FrameMeta {
                name,
                stamp: i as f64 * 0.1,
                b_inf: Some([0.05, 0.3, 0.4]),
                intrinsics: None,
            },
            p,
        );
        out.rgb.push(rgb);
        out.depth.push(depth);
        out.dynamic.push(dynamic);
        out.classes.push(classes);
        out.poses.push(p);
    }
    w.finish().unwrap();
    out
}

fn max_pose_diff(a: &Mat4, b: &Mat4) -> f64 {
    (0..4)
        .flat_map(|i| (0..4).map(move |j| (a[i][j] - b[i][j]).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn every_file_kind_round_trips() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    let w = write_sequence(&dir, 3);
    let s = Sequence::open(&dir).unwrap();
    assert_eq!(s.len(), 3, "frame count");
    for i in 0..3 {
        assert_eq!(
            s.rgb(Layer::Images, i).unwrap().data,
            w.rgb[i],
            "8-bit rgb exact"
        );
        assert_eq!(
            s.depth(i).unwrap().unwrap(),
            w.depth[i],
            "float depth exact"
        );
        assert_eq!(
            s.mask(MaskKind::Dynamic, i).unwrap().unwrap(),
            w.dynamic[i],
            "mask"
        );
        assert_eq!(s.class_map(i).unwrap().unwrap(), w.classes[i], "class map");
        assert!(
            s.mask(MaskKind::Water, i).unwrap().is_none(),
            "absent mask is None"
        );
        let p = s.poses.as_ref().unwrap();
        assert!(
            max_pose_diff(&p[i], &w.poses[i]) < 1e-8,
            "TUM pose round trip"
        );
        let cam = s.camera(i).unwrap();
        assert_eq!(
            (cam.fx, cam.fy, cam.cx, cam.cy),
            (20.0, 21.0, 12.0, 8.0),
            "intrinsics"
        );
    }
    // Per-pixel medium for frame 0, the uniform one of sequence.json for the others.
    assert_eq!(
        s.medium(0).unwrap().unwrap(),
        w.medium,
        "per-pixel medium file"
    );
    let m1 = s.medium(1).unwrap().unwrap();
    assert_eq!(m1.beta_d[..3], [0.4, 0.1, 0.05], "uniform medium");
    assert_eq!(m1.b_inf, [0.05, 0.3, 0.4], "frame veiling light");
    // The 16-bit PNG alone: 1 mm steps.
    for i in 0..3 {
        std::fs::remove_file(dir.join(format!("depth/{}.safetensors", frame_name(i)))).unwrap();
    }
    let d = s.depth(0).unwrap().unwrap();
    let err = d
        .iter()
        .zip(&w.depth[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        err <= 0.0005 + 1e-6,
        "16-bit depth within half a step, got {err}"
    );
    // COLMAP poses equal the TUM ones.
    let model = read_colmap_text(&dir.join("poses/colmap")).unwrap();
    assert_eq!(model.images.len(), 3, "COLMAP images");
    assert_eq!(model.cameras.len(), 1, "one shared camera");
    assert_eq!(
        model.cameras[0].pinhole().unwrap(),
        [20.0, 21.0, 12.0, 8.0],
        "COLMAP intrinsics"
    );
    for (im, p) in model.images.iter().zip(&w.poses) {
        assert!(max_pose_diff(&im.cam_from_world, p) < 1e-8, "COLMAP pose");
    }
    std::fs::remove_file(dir.join(TUM_FILE)).unwrap();
    let s2 = Sequence::open(&dir).unwrap();
    let p2 = s2.poses.unwrap();
    assert!(
        max_pose_diff(&p2[2], &w.poses[2]) < 1e-8,
        "poses from COLMAP when TUM is absent"
    );
}

#[test]
fn colmap_reader_takes_empty_point_lines_and_other_models() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    std::fs::write(
        d.join("cameras.txt"),
        "# comment\n1 SIMPLE_RADIAL 640 480 500 320 240 0.01\n2 OPENCV 640 480 510 505 321 239 0.1 0.01 0 0\n",
    )
    .unwrap();
    std::fs::write(
        d.join("images.txt"),
        "# header\n2 1 0 0 0 1 2 3 2 img10.png\n\n1 0.7071067811865476 0.7071067811865476 0 0 0 0 0 1 img2.png\n100.0 200.0 -1 5 6 7\n",
    )
    .unwrap();
    let m = read_colmap_text(d).unwrap();
    assert_eq!(m.images.len(), 2, "two images");
    assert_eq!(m.images[0].name, "img10.png", "sorted by name");
    assert_eq!(
        m.cameras[0].pinhole().unwrap(),
        [500.0, 500.0, 320.0, 240.0],
        "SIMPLE_RADIAL"
    );
    assert_eq!(
        m.cameras[1].pinhole().unwrap(),
        [510.0, 505.0, 321.0, 239.0],
        "OPENCV"
    );
    let p = &m.images[1].cam_from_world; // 90 degrees about x
    assert!(
        (p[1][2] + 1.0).abs() < 1e-12 && (p[2][1] - 1.0).abs() < 1e-12,
        "rotation {p:?}"
    );
    assert_eq!(m.images[0].cam_from_world[0][3], 1.0, "translation");
    // A pose line referring to an unknown camera is refused, naming the file and the line.
    std::fs::write(d.join("images.txt"), "1 1 0 0 0 0 0 0 9 a.png\n\n").unwrap();
    let e = read_colmap_text(d).unwrap_err().to_string();
    assert!(
        e.contains("images.txt") && e.contains("line 1") && e.contains("camera 9"),
        "{e}"
    );
}

fn expect_err(dir: &Path, needles: &[&str]) {
    match Sequence::open(dir) {
        Ok(_) => panic!("{} opened although broken", dir.display()),
        Err(e) => {
            let s = e.to_string();
            for n in needles {
                assert!(s.contains(n), "error {s:?} should mention {n:?}");
            }
        }
    }
}

#[test]
fn bad_folders_give_errors_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    write_sequence(&dir, 2);
    let meta_path = dir.join(META_FILE);
    let good = std::fs::read_to_string(&meta_path).unwrap();

    std::fs::write(&meta_path, "{ not json").unwrap();
    expect_err(&dir, &["sequence.json", "invalid"]);
    std::fs::write(&meta_path, good.replace("\"version\": 1", "\"version\": 7")).unwrap();
    expect_err(&dir, &["sequence.json", "version 7"]);
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["frames"] = serde_json::json!([]);
    std::fs::write(&meta_path, v.to_string()).unwrap();
    expect_err(&dir, &["sequence.json", "no frames"]);
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["frames"][1]["name"] = v["frames"][0]["name"].clone();
    std::fs::write(&meta_path, v.to_string()).unwrap();
    expect_err(&dir, &["appears twice"]);
    // A size that lies (1e8 x 1e8 pixels) is refused before anything of it is allocated.
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["width"] = serde_json::json!(100_000_000u64);
    v["height"] = serde_json::json!(100_000_000u64);
    std::fs::write(&meta_path, v.to_string()).unwrap();
    expect_err(&dir, &["sequence.json", "above the limit"]);
    std::fs::write(&meta_path, &good).unwrap();

    // Poses that do not match the frames.
    let tum = dir.join(TUM_FILE);
    let tum_text = std::fs::read_to_string(&tum).unwrap();
    let one_line: String = tum_text.lines().take(2).map(|l| format!("{l}\n")).collect();
    std::fs::write(&tum, one_line).unwrap();
    expect_err(&dir, &["tum.txt", "1 poses for 2 frames"]);
    std::fs::write(&tum, tum_text.replace("0.100000 ", "0.300000 ")).unwrap();
    expect_err(&dir, &["tum.txt", "timestamp"]);
    std::fs::write(&tum, "0.0 1 2 nan 0 0 0 1\n0.1 1 2 3 0 0 0 1\n").unwrap();
    expect_err(&dir, &["tum.txt", "line 1"]);
    std::fs::write(&tum, &tum_text).unwrap();

    let s = Sequence::open(&dir).unwrap();
    // A truncated PNG, an image of the wrong size, a colour mask, a class out of range.
    let img = dir.join("images/000001.png");
    let bytes = std::fs::read(&img).unwrap();
    std::fs::write(&img, &bytes[..bytes.len() / 2]).unwrap();
    let e = s.rgb(Layer::Images, 1).unwrap_err().to_string();
    assert!(e.contains("000001.png") && e.contains("decode"), "{e}");
    nemosplat_data::io::write_rgb_png(&img, &[0.5; 3 * 4 * 4], 4, 4).unwrap();
    let e = s.rgb(Layer::Images, 1).unwrap_err().to_string();
    assert!(e.contains("000001.png") && e.contains("4x4"), "{e}");
    let mask = dir.join("masks/dynamic/000000.png");
    nemosplat_data::io::write_rgb_png(&mask, &vec![1.0; 3 * W * H], W, H).unwrap();
    let e = s.mask(MaskKind::Dynamic, 0).unwrap_err().to_string();
    assert!(
        e.contains("000000.png") && e.contains("single-channel"),
        "{e}"
    );
    nemosplat_data::io::write_gray_png(&dir.join("masks/class/000000.png"), &vec![3; W * H], W, H)
        .unwrap();
    let e = s.class_map(0).unwrap_err().to_string();
    assert!(e.contains("class index 3"), "{e}");
    // A depth tensor of the wrong shape.
    nemosplat_data::io::write_f32_safetensors(
        &dir.join("depth/000000.safetensors"),
        &[("depth", vec![2, 3], &[0.0; 6])],
    )
    .unwrap();
    let e = s.depth(0).unwrap_err().to_string();
    assert!(
        e.contains("000000.safetensors") && e.contains("[2, 3]"),
        "{e}"
    );
    // No sequence.json at all.
    std::fs::remove_file(&meta_path).unwrap();
    expect_err(&dir, &["sequence.json"]);
}

#[test]
fn writing_is_all_or_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    // Dropped before finish: nothing at the destination, no staging folder left.
    {
        let w = SequenceWriter::create(&dir, meta(), Overwrite::Refuse).unwrap();
        w.write_rgb(Layer::Images, "000000", &vec![0.0; 3 * W * H])
            .unwrap();
    }
    assert!(!dir.exists(), "no half-written sequence");
    assert_eq!(
        std::fs::read_dir(tmp.path()).unwrap().count(),
        0,
        "staging folder removed"
    );
    // A sequence with no frames is refused at finish, leaving nothing.
    let w = SequenceWriter::create(&dir, meta(), Overwrite::Refuse).unwrap();
    assert!(w.finish().is_err(), "empty sequence refused");
    assert!(!dir.exists(), "nothing written");
    // An existing sequence is kept unless replacement is asked for, and replaced only when done.
    let first = write_sequence(&dir, 2);
    let e = SequenceWriter::create(&dir, meta(), Overwrite::Refuse)
        .unwrap_err()
        .to_string();
    assert!(e.contains("already exists"), "{e}");
    {
        let w = SequenceWriter::create(&dir, meta(), Overwrite::Replace).unwrap();
        w.write_rgb(Layer::Images, "000000", &vec![0.0; 3 * W * H])
            .unwrap();
        // dropped: the old sequence must be intact
    }
    let s = Sequence::open(&dir).unwrap();
    assert_eq!(
        s.rgb(Layer::Images, 1).unwrap().data,
        first.rgb[1],
        "old sequence intact"
    );
    let mut w = SequenceWriter::create(&dir, meta(), Overwrite::Replace).unwrap();
    w.write_rgb(Layer::Images, "000000", &vec![1.0; 3 * W * H])
        .unwrap();
    w.push_frame(
        FrameMeta {
            name: "000000".into(),
            stamp: 0.0,
            b_inf: None,
            intrinsics: None,
        },
        poses::identity(),
    );
    w.finish().unwrap();
    let s = Sequence::open(&dir).unwrap();
    assert_eq!(s.len(), 1, "replaced");
    assert_eq!(
        std::fs::read_dir(tmp.path()).unwrap().count(),
        1,
        "only the sequence is left"
    );
}
