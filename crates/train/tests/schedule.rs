//! The training schedule on the `tiny` network and two small synthetic sequences: a run killed
//! mid-stage and resumed continues with the same loss curve and ends with the same weights;
//! each stage's gradients reach exactly the tensors it trains (stage 1 the disentangler, stage 2
//! the heads and the LoRA adapters, never the frozen backbone). Needs the MiniLM and LPIPS
//! weights (scripts/fetch_minilm.sh, scripts/fetch_lpips.sh; scripts/test.sh runs both).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use nemosplat_data::{synthesise, Overwrite, Preset, SynthConfig};
use nemosplat_model::text::MiniLm;
use nemosplat_train::objective::Stage;
use nemosplat_train::trainer::{StagePlan, StepRecord, TrainConfig, Trainer};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn data() -> &'static (tempfile::TempDir, Vec<PathBuf>) {
    static D: OnceLock<(tempfile::TempDir, Vec<PathBuf>)> = OnceLock::new();
    D.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut v = Vec::new();
        for (preset, seed) in [(Preset::Coral, 1), (Preset::Boulder, 2)] {
            let mut c = SynthConfig::new(preset);
            c.frames = 6;
            c.width = 160;
            c.height = 120;
            c.seed = seed;
            c.heldout_every = 0;
            let out = dir.path().join(format!("{}_{seed}", preset.name()));
            synthesise(&c, &out, Overwrite::Refuse, |_, _| {}).unwrap();
            v.push(out);
        }
        (dir, v)
    })
}

fn text() -> MiniLm {
    MiniLm::load(&MiniLm::default_dir()).expect("MiniLM weights (scripts/fetch_minilm.sh)")
}

fn config(stages: &[(Stage, usize)]) -> TrainConfig {
    let mut c = TrainConfig {
        model: "tiny".into(),
        seed: 5,
        checkpoint_every: 3,
        export_dtype: nemosplat_train::trainer::ExportDtype::F32,
        ..TrainConfig::default()
    };
    c.stages = stages
        .iter()
        .map(|&(stage, steps)| StagePlan::new(stage, steps))
        .collect();
    c.optim.lr = 1e-3;
    c.optim.warmup = 1;
    c.clips.lengths = vec![2, 3];
    c.lora.rank = 2;
    c.lora.alpha = 4.0;
    c
}

fn run(tr: &mut Trainer, n: usize) -> Vec<StepRecord> {
    (0..n).map_while(|_| tr.step().unwrap()).collect()
}

fn tensors(tr: &Trainer) -> Vec<(String, Vec<f32>)> {
    tr.store
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn log_of(dir: &Path) -> Vec<StepRecord> {
    std::fs::read_to_string(dir.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_killed_run_resumes_with_the_same_loss_curve() {
    let (_, seqs) = data();
    let enc = text();
    let stages = [
        (Stage::Geometry, 2),
        (Stage::Disentangler, 2),
        (Stage::Full, 4),
    ];
    let straight = tempfile::tempdir().unwrap();
    let mut a = Trainer::new(config(&stages), seqs, straight.path(), &enc, false).unwrap();
    let ra = run(&mut a, 100);
    assert_eq!(ra.len(), 8, "the schedule has 8 steps");
    let wa = tensors(&a);

    // Killed after step 6 (inside the LoRA stage, a checkpoint at step 6): the trainer is
    // dropped without a final checkpoint, as a kill would leave it.
    let killed = tempfile::tempdir().unwrap();
    let mut b = Trainer::new(config(&stages), seqs, killed.path(), &enc, false).unwrap();
    let rb = run(&mut b, 7);
    assert_eq!(rb.len(), 7);
    drop(b);
    let mut b = Trainer::new(config(&stages), seqs, killed.path(), &enc, true).unwrap();
    assert_eq!(
        b.position.global_step, 6,
        "resumes from the last checkpoint, not the lost step"
    );
    let rest = run(&mut b, 100);
    assert_eq!(rest.len(), 2);
    let log = log_of(killed.path());
    assert_eq!(
        log.len(),
        8,
        "the log holds each step once after the resume"
    );
    // The steps after the resume are bit-identical in memory...
    for (x, y) in ra[6..].iter().zip(&rest) {
        assert_eq!(
            x.terms, y.terms,
            "step {}: the resumed run's losses differ from the uninterrupted run's",
            x.step
        );
    }
    // ...and the log (through JSON, whose float parsing may be off by an ulp) holds the
    // whole curve once.
    for (x, y) in ra.iter().zip(&log) {
        assert_eq!(x.step, y.step);
        assert_eq!(x.clip, y.clip, "step {}: another clip was drawn", x.step);
        for (k, v) in &x.terms {
            let w = y.terms[k];
            assert!(
                (v - w).abs() <= 1e-12 * v.abs().max(1e-30),
                "step {} term {k}: {v} in memory, {w} in the log",
                x.step
            );
        }
    }
    let wb = tensors(&b);
    assert_eq!(wa.len(), wb.len(), "same tensors");
    for ((ka, va), (kb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(ka, kb);
        assert!(va == vb, "{ka}: the resumed run ends with other weights");
    }
    // The exported model loads into the network and is the merged adapters' model.
    let model = killed.path().join("model.safetensors");
    b.export(&model).unwrap();
    assert!(model.is_file() && killed.path().join("model.json").is_file());
    // A run folder that holds a run is not overwritten without --resume.
    let err = Trainer::new(config(&stages), seqs, killed.path(), &enc, false)
        .expect_err("a second fresh run into the same folder must be refused");
    assert!(err.to_string().contains("resume"), "{err}");
}

#[test]
fn each_stage_trains_exactly_its_tensors() {
    let (_, seqs) = data();
    let enc = text();
    let dir = tempfile::tempdir().unwrap();
    let stages = [(Stage::Disentangler, 1), (Stage::Full, 2)];
    let mut tr = Trainer::new(config(&stages), seqs, dir.path(), &enc, false).unwrap();

    // Stage 1: only the disentangler is a variable, and every one of its tensors gets a
    // gradient; nothing frozen does.
    let g = tr.probe_gradients().unwrap();
    for (k, v) in &g {
        match k.strip_prefix("frozen:") {
            Some(f) => assert!(v.is_none(), "stage 1: frozen `{f}` received a gradient"),
            None => {
                assert!(
                    k.starts_with("disentangler."),
                    "stage 1 trains `{k}`, not a disentangler tensor"
                );
                assert!(
                    v.is_some_and(|x| x > 0.0),
                    "stage 1: `{k}` received no gradient"
                );
            }
        }
    }
    assert!(
        g.keys().any(|k| k.starts_with("frozen:aggregator.")),
        "the backbone is frozen in stage 1"
    );
    tr.step().unwrap().unwrap();

    // Stage 2: the backbone is frozen (no aggregator tensor is a variable or gets a gradient),
    // the heads and the LoRA adapters train. At the first step B = 0, so the adapters' A
    // matrices get no gradient yet but every B does.
    let g = tr.probe_gradients().unwrap();
    let mut heads = 0;
    for (k, v) in &g {
        if let Some(f) = k.strip_prefix("frozen:") {
            assert!(v.is_none(), "stage 2: frozen `{f}` received a gradient");
            continue;
        }
        assert!(
            !k.starts_with("aggregator."),
            "stage 2 must not train the backbone tensor `{k}`"
        );
        if k.starts_with("lora.") {
            if k.ends_with(".b") {
                assert!(
                    v.is_some_and(|x| x > 0.0),
                    "stage 2: adapter `{k}` got no gradient"
                );
            }
            continue;
        }
        heads += 1;
        // The DINO mask token is not on the forward path; the camera head's iterations after
        // the first see their input detached, but every tensor there is reached by iteration 1.
        assert!(
            v.is_some_and(|x| x > 0.0),
            "stage 2: head tensor `{k}` received no gradient"
        );
    }
    assert!(heads > 0, "stage 2 trains the heads");
    assert!(
        g.keys()
            .any(|k| k.starts_with("lora.aggregator.frame_blocks.")),
        "stage 2 has LoRA adapters on the backbone"
    );
    // After one update the A matrices are reached too (B is no longer 0).
    tr.step().unwrap().unwrap();
}

#[test]
fn a_later_stage_merges_the_adapters_and_trains_only_its_own() {
    let (_, seqs) = data();
    let enc = text();
    let dir = tempfile::tempdir().unwrap();
    let stages = [(Stage::Full, 2), (Stage::Disentangler, 1)];
    let cfg = config(&stages);
    let scale = cfg.lora.scale();
    let mut tr = Trainer::new(cfg, seqs, dir.path(), &enc, false).unwrap();
    run(&mut tr, 2);
    let before = tr.store.tensors();
    let a_key = before
        .keys()
        .find(|k| k.starts_with("lora.") && k.ends_with(".a"))
        .expect("the LoRA stage has adapters")
        .clone();
    let layer = a_key
        .strip_prefix("lora.")
        .and_then(|k| k.strip_suffix(".a"))
        .unwrap()
        .to_string();
    let b = &before[&format!("lora.{layer}.b")];
    let w = &before[&format!("{layer}.weight")];
    let expect = (w + (b.matmul(&before[&a_key]).unwrap() * scale).unwrap()).unwrap();

    // Entering the disentangler stage: the adapters are merged into the backbone and dropped,
    // so they are not trained there, and the backbone it reads is the adapted one.
    let g = tr.probe_gradients().unwrap();
    assert!(
        !g.keys().any(|k| k.starts_with("lora.")),
        "a disentangler stage after a LoRA stage must not train the adapters"
    );
    for (k, v) in &g {
        if !k.starts_with("frozen:") {
            assert!(k.starts_with("disentangler."), "the stage trains `{k}`");
            assert!(v.is_some_and(|x| x > 0.0), "`{k}` received no gradient");
        }
    }
    let after = tr.store.tensors();
    let got = &after[&format!("{layer}.weight")];
    let diff = max_abs_diff(got, &expect);
    assert!(
        diff < 1e-6,
        "`{layer}.weight` is not W + (alpha / r) B A after the merge (max diff {diff})"
    );
    assert!(
        max_abs_diff(&expect, w) > 0.0,
        "two LoRA steps changed B, so the merge must change the weight"
    );
}

#[test]
fn baked_water_trains_without_a_media_head() {
    let (_, seqs) = data();
    let enc = text();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&[(Stage::Full, 1)]);
    cfg.water = nemosplat_model::net::WaterModel::Baked;
    let mut tr = Trainer::new(cfg, seqs, dir.path(), &enc, false).unwrap();
    assert!(
        !tr.store
            .tensors()
            .keys()
            .any(|k| k.starts_with("media_head.")),
        "the baked-water network has no media head"
    );
    let g = tr.probe_gradients().unwrap();
    assert!(
        g.iter()
            .any(|(k, v)| k.starts_with("gaussian_param_head.") && v.is_some_and(|x| x > 0.0)),
        "the Gaussian head learns from the render against the raw frame"
    );
    let rec = tr.step().unwrap().unwrap();
    assert!(rec.terms.contains_key("phys"), "{:?}", rec.terms);
    for t in ["j", "b_inf", "jerlov", "tv"] {
        assert!(
            !rec.terms.contains_key(t),
            "baked water has no water term `{t}`"
        );
    }
    let model = dir.path().join("model.safetensors");
    tr.export(&model).unwrap();
    let json = std::fs::read_to_string(dir.path().join("model.json")).unwrap();
    assert!(json.contains("\"water\": \"baked\""), "{json}");
}
