//! Training: every parameter on the forward path receives a gradient; the analytic gradients
//! equal central finite differences in f64; a LoRA adapter with zero B changes nothing and, with
//! the backbone frozen, only adapters receive gradients.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on broken fixtures

mod common;

use candle_core::{DType, Tensor, Var};
use common::{cases, config, tensors};
use nemosplat_model::lora::{attach, freeze_backbone, LoraConfig, LoraTarget};
use nemosplat_model::{Checkpoint, GeometryConfig, GeometryNet, GeometryOutput};
use std::collections::HashMap;

fn setup(dtype: DType) -> (HashMap<String, Var>, GeometryConfig, Tensor) {
    let (name, j) = cases("batch").into_iter().next().unwrap();
    let t = tensors(&name);
    let vars: HashMap<String, Var> = t
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("weights.").map(|s| {
                (
                    s.to_string(),
                    Var::from_tensor(&v.to_dtype(dtype).unwrap()).unwrap(),
                )
            })
        })
        .collect();
    // Two frames keep the finite-difference test quick.
    let images = t["input.images"]
        .narrow(1, 0, 2)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    (vars, config(&j), images)
}

fn build(vars: &HashMap<String, Var>, cfg: &GeometryConfig, dtype: DType) -> GeometryNet {
    let m: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    GeometryNet::from_checkpoint(&Checkpoint::from_tensors("vars", m, dtype), cfg).unwrap()
}

/// A loss touching every output: weighted sums of depth, confidence and the first `iterations`
/// pose iterations.
fn loss_upto(o: &GeometryOutput, iterations: usize) -> Tensor {
    let d = o.depth.sqr().unwrap().mean_all().unwrap();
    let c = o.depth_conf.log().unwrap().mean_all().unwrap();
    let mut l = (d + c).unwrap();
    for (k, p) in o.pose_iterations.iter().take(iterations).enumerate() {
        l = (l + (p.sqr().unwrap().mean_all().unwrap() * (0.5 + k as f64)).unwrap()).unwrap();
    }
    l
}

fn loss(o: &GeometryOutput) -> Tensor {
    loss_upto(o, usize::MAX)
}

/// The loss for finite differences: the camera head feeds its estimate back *detached* (as the
/// reference does), so later iterations have a stop-gradient that finite differences cannot
/// see; only the first iteration enters.
fn fd_loss(o: &GeometryOutput) -> Tensor {
    loss_upto(o, 1)
}

#[test]
fn every_parameter_receives_a_gradient() {
    let (vars, cfg, images) = setup(DType::F32);
    let net = build(&vars, &cfg, DType::F32);
    let grads = loss(&net.forward_batch(&images).unwrap())
        .backward()
        .unwrap();
    let mut missing = Vec::new();
    for (k, v) in &vars {
        // The mask token is only used by DINOv2's masked-image pre-training, never at inference.
        if k.ends_with("patch_embed.mask_token") {
            assert!(grads.get(v.as_tensor()).is_none(), "mask token is unused");
            continue;
        }
        match grads.get(v.as_tensor()) {
            Some(g)
                if g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0 => {}
            _ => missing.push(k.clone()),
        }
    }
    missing.sort();
    assert!(
        missing.is_empty(),
        "no gradient for {} tensors: {missing:?}",
        missing.len()
    );
}

#[test]
fn gradients_equal_finite_differences_in_f64() {
    let (vars, cfg, images) = setup(DType::F64);
    let net = build(&vars, &cfg, DType::F64);
    let grads = fd_loss(&net.forward_batch(&images).unwrap())
        .backward()
        .unwrap();
    let probes = [
        ("aggregator.patch_embed.pos_embed", 77),
        ("aggregator.patch_embed.blocks.1.attn.qkv.weight", 1000),
        ("aggregator.frame_blocks.0.attn.q_norm.weight", 3),
        ("aggregator.global_blocks.1.attn.qkv.weight", 4000),
        ("aggregator.global_blocks.0.ls1.gamma", 10),
        ("aggregator.camera_token", 70),
        ("camera_head.poseLN_modulation.1.weight", 123),
        ("camera_head.trunk.1.mlp.fc1.weight", 999),
        ("depth_head.resize_layers.0.weight", 100),
        ("depth_head.resize_layers.3.weight", 50),
        ("depth_head.scratch.refinenet1.resConfUnit1.conv1.weight", 7),
        ("depth_head.scratch.output_conv2.0.bias", 2),
    ];
    let h = 1e-5;
    for (key, idx) in probes {
        let v = &vars[key];
        let an: Vec<f64> = grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let eval = |delta: f64| -> f64 {
            let mut p = base.clone();
            p[idx] += delta;
            let mut vs = vars.clone();
            vs.insert(
                key.to_string(),
                Var::from_tensor(&Tensor::from_vec(p, v.shape(), v.device()).unwrap()).unwrap(),
            );
            let net = build(&vs, &cfg, DType::F64);
            fd_loss(&net.forward_batch(&images).unwrap())
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        let scale = an.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        eprintln!("{key}[{idx}]: analytic {:.6e} fd {fd:.6e}", an[idx]);
        assert!(
            // h = 1e-5 balances round-off of the long f64 sums (~1e-9 on the difference
            // quotient) against truncation at ReLU kinks; a wrong backward is off by O(1).
            (fd - an[idx]).abs() <= 2e-4 * an[idx].abs() + 1e-6 * scale + 2e-9,
            "{key}[{idx}]: analytic {} vs finite difference {fd}",
            an[idx]
        );
    }
}

#[test]
fn lora_with_zero_b_is_the_base_layer_and_only_adapters_train() {
    let (vars, cfg, images) = setup(DType::F32);
    let base = build(&vars, &cfg, DType::F32);
    let before = base.forward_batch(&images).unwrap();
    let mut net = base.clone();
    let lcfg = LoraConfig {
        rank: 4,
        alpha: 8.0,
        targets: vec![
            LoraTarget::Qkv,
            LoraTarget::Proj,
            LoraTarget::Fc1,
            LoraTarget::Fc2,
        ],
        layers: Some(vec![1]),
        seed: 3,
    };
    let adapters = attach(&mut net.aggregator, &lcfg).unwrap();
    assert_eq!(
        adapters.len(),
        2 * 4 * 2,
        "A and B for 4 linears of 2 blocks"
    );
    let after = net.forward_batch(&images).unwrap();
    for (a, b) in after.tokens.iter().zip(&before.tokens) {
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0, "zero-B adapter changes nothing");
    }
    freeze_backbone(&mut net.aggregator);
    let grads = loss(&net.forward_batch(&images).unwrap())
        .backward()
        .unwrap();
    for (k, v) in &vars {
        if k.starts_with("aggregator.") {
            assert!(
                grads.get(v.as_tensor()).is_none(),
                "frozen backbone tensor {k} got a gradient"
            );
        }
    }
    assert!(
        grads
            .get(vars["camera_head.embed_pose.weight"].as_tensor())
            .is_some(),
        "heads still train"
    );
    for (i, a) in adapters.iter().enumerate() {
        let g = grads
            .get(a.as_tensor())
            .unwrap_or_else(|| panic!("adapter {i} has no gradient"));
        let s = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // With B = 0 the gradient of A is zero; B's is not.
        if i % 2 == 1 {
            assert!(s > 0.0, "adapter B {i} gets a non-zero gradient");
        }
    }
}
