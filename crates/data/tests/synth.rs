//! `nemosplat synth`: the ground truth obeys the formation model (restoration from the written
//! files reaches 40 dB), the masks are exactly where the definitions put them, runs are
//! deterministic to the byte, and held-out views sit between their frames.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken inputs

use nemosplat_data::format::{Sequence, HELDOUT_DIR};
use nemosplat_data::synth::{World, WATER_DEPTH};
use nemosplat_data::{synthesise, Layer, MaskKind, Overwrite, Preset, SynthConfig};
use nemosplat_medium::{restore, transmission_ok, DEFAULT_T_MIN};
use nemosplat_splat::sh::SH_C0;
use nemosplat_splat::{render, RenderSettings};
use std::path::{Path, PathBuf};

fn small(preset: Preset, seed: u64, frames: usize) -> SynthConfig {
    SynthConfig {
        frames,
        width: 160,
        height: 120,
        seed,
        ..SynthConfig::new(preset)
    }
}

#[test]
fn restoring_the_written_frames_with_the_true_medium_reaches_40_db() {
    for preset in Preset::ALL {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join(preset.name());
        let report =
            synthesise(&small(preset, 11, 12), &dir, Overwrite::Refuse, |_, _| {}).unwrap();
        let seq = Sequence::open(&dir).unwrap();
        assert_eq!(seq.len(), 12, "frames");
        let (mut se, mut n, mut total) = (0.0f64, 0usize, 0usize);
        for i in 0..seq.len() {
            let obs = seq.rgb(Layer::Images, i).unwrap();
            let clean = seq.rgb(Layer::Clean, i).unwrap();
            let depth = seq.depth(i).unwrap().unwrap();
            let medium = seq.medium(i).unwrap().unwrap();
            let ok = transmission_ok(&depth, &medium, DEFAULT_T_MIN).unwrap();
            let j = restore(&obs.data, &depth, &medium, DEFAULT_T_MIN).unwrap();
            for (p, &good) in ok.iter().enumerate() {
                total += 1;
                if good {
                    n += 1;
                    for c in 0..3 {
                        let d = (j[3 * p + c].clamp(0.0, 1.0) - clean.data[3 * p + c]) as f64;
                        se += d * d;
                    }
                }
            }
        }
        let coverage = n as f64 / total as f64;
        let psnr = -10.0 * (se / (3 * n) as f64).log10();
        eprintln!(
            "{}: restoration {psnr:.2} dB on {:.1} % of pixels",
            preset.name(),
            100.0 * coverage
        );
        assert!(
            coverage > 0.3,
            "{}: only {:.1} % of pixels scored",
            preset.name(),
            100.0 * coverage
        );
        assert!(
            psnr >= 40.0,
            "{}: restoration PSNR {psnr:.2} dB < 40",
            preset.name()
        );
        let (se8, n8) = report.restore_se_8bit;
        let reported = -10.0 * (se8 / n8 as f64).log10();
        assert!(
            (reported - psnr).abs() < 0.05,
            "the report ({reported:.3}) measures what the files give ({psnr:.3})"
        );
    }
}

/// Per-pixel alpha contributed by the Gaussians for which `on(g)` holds, rendered with colour 1
/// for those and 0 for the others.
fn contribution(world: &World, f: f64, on: impl Fn(usize, u8) -> bool) -> Vec<f32> {
    let (dynamic, ids) = world.dynamic_at(f);
    let mut g = world.static_gaussians.clone();
    let ns = g.len();
    g.extend(&dynamic).unwrap();
    for (k, sh) in g.sh.chunks_exact_mut(3).enumerate() {
        let class = if k < ns { 0 } else { ids[k - ns] };
        let v = if on(k, class) { 1.0 } else { 0.0 };
        sh.fill(((v - 0.5) / SH_C0) as f32);
    }
    let r = render(&g, &world.camera(f), &RenderSettings::default()).unwrap();
    r.rgb.chunks_exact(3).map(|c| c[0]).collect()
}

#[test]
fn masks_are_exactly_where_the_definitions_put_them() {
    for preset in Preset::ALL {
        let world = World::new(&small(preset, 5, 24)).unwrap();
        let ns = world.static_gaussians.len();
        let mut dynamic_pixels = 0;
        let mut seen = vec![false; world.classes.len()];
        for f in [0.0, 7.5, 15.0, 23.0] {
            let t = world.render_frame(f).unwrap();
            // Dynamic alpha computed the other way round: total alpha minus what the static
            // Gaussians contribute.
            let stat = contribution(&world, f, |k, _| k < ns);
            for p in 0..t.alpha.len() {
                let dyn_alpha = t.alpha[p] - stat[p];
                if (dyn_alpha - 0.5).abs() > 1e-4 {
                    assert_eq!(
                        t.dynamic_mask[p],
                        dyn_alpha >= 0.5,
                        "{} f={f} pixel {p}: dynamic alpha {dyn_alpha}",
                        preset.name()
                    );
                }
                assert_eq!(
                    t.water_mask[p],
                    t.alpha[p] < 0.5,
                    "water mask = alpha < 0.5"
                );
                if t.water_mask[p] {
                    assert_eq!(t.depth[p], WATER_DEPTH, "open water gets the water depth");
                } else {
                    assert!(
                        t.depth[p] > 0.0 && t.depth[p] < 60.0,
                        "surface depth {}",
                        t.depth[p]
                    );
                }
                assert_eq!(
                    t.class_map[p] != 0,
                    t.dynamic_mask[p],
                    "class exactly on the mask"
                );
            }
            dynamic_pixels += t.dynamic_mask.iter().filter(|&&m| m).count();
            // The class of a pixel is the class that contributes most there.
            let per_class: Vec<Vec<f32>> = (1..=world.classes.len() as u8)
                .map(|c| contribution(&world, f, |k, class| k >= ns && class == c))
                .collect();
            for p in 0..t.alpha.len() {
                let k = t.class_map[p] as usize;
                if k == 0 {
                    continue;
                }
                seen[k - 1] = true;
                for other in &per_class {
                    assert!(
                        per_class[k - 1][p] >= other[p] - 1e-5,
                        "{} pixel {p}: class {k} is not the largest contributor",
                        preset.name()
                    );
                }
            }
        }
        assert!(
            dynamic_pixels > 200,
            "{}: only {dynamic_pixels} dynamic pixels",
            preset.name()
        );
        for (k, s) in seen.iter().enumerate() {
            assert!(
                s,
                "{}: class {:?} never visible",
                preset.name(),
                world.classes[k]
            );
        }
    }
}

fn files(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_another_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = small(Preset::Coral, 7, 5);
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    synthesise(&cfg, &a, Overwrite::Refuse, |_, _| {}).unwrap();
    // A different thread count must not change a byte.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| synthesise(&cfg, &b, Overwrite::Refuse, |_, _| {}))
        .unwrap();
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(fa, fb, "same files");
    assert!(fa.len() > 40, "{} files", fa.len());
    for f in &fa {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{} differs",
            f.display()
        );
    }
    let c = tmp.path().join("c");
    synthesise(
        &SynthConfig { seed: 8, ..cfg },
        &c,
        Overwrite::Refuse,
        |_, _| {},
    )
    .unwrap();
    let img = "images/000000.png";
    assert!(
        std::fs::read(a.join(img)).unwrap() != std::fs::read(c.join(img)).unwrap(),
        "seed changes the scene"
    );
}

#[test]
fn heldout_views_sit_between_their_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let cfg = SynthConfig {
        heldout_every: 2,
        ..small(Preset::Boulder, 3, 9)
    };
    let report = synthesise(&cfg, &dir, Overwrite::Refuse, |_, _| {}).unwrap();
    assert_eq!(report.heldout, 4, "held-out after frames 0, 2, 4, 6");
    let seq = Sequence::open(&dir).unwrap();
    let held = seq.heldout().unwrap().expect("heldout/ sequence");
    assert_eq!(held.root, dir.join(HELDOUT_DIR), "nested folder");
    let centre = |s: &Sequence, i: usize| {
        let w = nemosplat_data::poses::invert_rigid(&s.poses.as_ref().unwrap()[i]);
        [w[0][3], w[1][3], w[2][3]]
    };
    for h in 0..held.len() {
        let i = 2 * h;
        assert!(
            (held.meta.frames[h].stamp - (i as f64 + 0.5) / cfg.fps).abs() < 1e-12,
            "stamp"
        );
        let (a, b, c) = (centre(&seq, i), centre(&seq, i + 1), centre(&held, h));
        let gap = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
        let off = (0..3)
            .map(|k| (c[k] - 0.5 * (a[k] + b[k])).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            gap > 0.05 && off < 0.1 * gap,
            "held-out {h}: {off} from the midpoint of a {gap} step"
        );
        for layer in [Layer::Images, Layer::Clean, Layer::Static] {
            held.rgb(layer, h).unwrap();
        }
        assert!(
            held.mask(MaskKind::Dynamic, h).unwrap().is_some(),
            "held-out masks"
        );
    }
}

#[test]
fn bad_configurations_are_refused_before_writing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("x");
    for cfg in [
        SynthConfig {
            frames: 0,
            ..SynthConfig::new(Preset::Boulder)
        },
        SynthConfig {
            width: 4,
            ..SynthConfig::new(Preset::Boulder)
        },
        SynthConfig {
            fps: f64::NAN,
            ..SynthConfig::new(Preset::Boulder)
        },
    ] {
        assert!(
            synthesise(&cfg, &dir, Overwrite::Refuse, |_, _| {}).is_err(),
            "{cfg:?} refused"
        );
        assert!(!dir.exists(), "nothing written for {cfg:?}");
    }
    assert!(
        "reef"
            .parse::<Preset>()
            .unwrap_err()
            .to_string()
            .contains("unknown preset"),
        "preset name"
    );
}
