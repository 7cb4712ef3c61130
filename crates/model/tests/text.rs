//! The MiniLM prompt encoder with the real weights (fetched by `scripts/fetch_minilm.sh`, which
//! the test command runs first): tokenisation and the semantic order of prompts.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nemosplat_model::text::{MiniLm, TextEncoder, WordPiece};

fn cos(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[test]
fn fish_is_closer_to_a_school_of_fish_than_to_rock() {
    let dir = MiniLm::default_dir();
    let m = MiniLm::load(&dir).unwrap_or_else(|e| panic!("{e} (run scripts/fetch_minilm.sh)"));
    assert_eq!(m.dim(), 384, "width");
    let tok = WordPiece::load(&dir.join("vocab.txt")).unwrap();
    assert_eq!(
        WordPiece::basic("A school of Fish, please!"),
        ["a", "school", "of", "fish", ",", "please", "!"],
        "basic tokenizer"
    );
    let ids = tok.encode("jellyfish", 512);
    assert_eq!(ids.first(), Some(&tok.cls), "[CLS] first");
    assert_eq!(ids.last(), Some(&tok.sep), "[SEP] last");
    let fish = m.encode("fish").unwrap();
    let norm: f32 = fish.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5, "unit embedding");
    let school = m.encode("a school of fish").unwrap();
    let rock = m.encode("rock").unwrap();
    let (a, b) = (cos(&fish, &school), cos(&fish, &rock));
    eprintln!("cos(fish, a school of fish) = {a:.4}, cos(fish, rock) = {b:.4}");
    assert!(a > b + 0.1, "fish ~ school of fish ({a}) > rock ({b})");
    let turtle = m.encode("sea turtle").unwrap();
    assert!(
        cos(&turtle, &m.encode("turtle").unwrap()) > cos(&turtle, &rock),
        "turtle"
    );
}

/// A small CLIP folder with random weights and Hugging Face names (no real CLIP weights can be
/// fetched here): it must load, encode, and refuse a renamed tensor by name.
fn write_clip(dir: &std::path::Path, rename: Option<(&str, &str)>) {
    use candle_core::{DType, Device, Tensor};
    use std::collections::HashMap;
    let (w, heads, layers, inter, proj, max_pos) =
        (32usize, 4usize, 2usize, 64usize, 16usize, 16usize);
    // Vocabulary: the 256 byte characters, each with and without `</w>`, a few merges.
    let mut vocab: Vec<String> = Vec::new();
    for b in 0..256u32 {
        let c = match b {
            33..=126 | 161..=172 | 174..=255 => char::from_u32(b).unwrap(),
            _ => continue,
        };
        vocab.push(c.to_string());
        vocab.push(format!("{c}</w>"));
    }
    let merges = ["f i", "fi s", "fis h</w>"];
    vocab.extend(["fi", "fis", "fish</w>", "<|startoftext|>", "<|endoftext|>"].map(String::from));
    let v: HashMap<String, usize> = vocab
        .iter()
        .enumerate()
        .map(|(i, s)| (s.clone(), i))
        .collect();
    std::fs::write(dir.join("vocab.json"), serde_json::to_string(&v).unwrap()).unwrap();
    std::fs::write(
        dir.join("merges.txt"),
        format!("#version: 0.2\n{}\n", merges.join("\n")),
    )
    .unwrap();
    let cfg = serde_json::json!({"projection_dim": proj, "text_config": {"hidden_size": w, "num_attention_heads": heads,
        "num_hidden_layers": layers, "intermediate_size": inter, "vocab_size": vocab.len(), "max_position_embeddings": max_pos}});
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let mut t: HashMap<String, Tensor> = HashMap::new();
    let mut k = 0u64;
    let mut rnd = |shape: &[usize]| {
        k += 1;
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i as u64 * 2654435761 + k * 97) % 1000) as f32 / 1000.0 - 0.5) * 0.2)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    };
    t.insert(
        "text_model.embeddings.token_embedding.weight".into(),
        rnd(&[vocab.len(), w]),
    );
    t.insert(
        "text_model.embeddings.position_embedding.weight".into(),
        rnd(&[max_pos, w]),
    );
    for i in 0..layers {
        let p = format!("text_model.encoder.layers.{i}");
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            t.insert(format!("{p}.self_attn.{n}.weight"), rnd(&[w, w]));
            t.insert(format!("{p}.self_attn.{n}.bias"), rnd(&[w]));
        }
        for n in ["layer_norm1", "layer_norm2"] {
            t.insert(
                format!("{p}.{n}.weight"),
                Tensor::ones(w, DType::F32, &Device::Cpu).unwrap(),
            );
            t.insert(format!("{p}.{n}.bias"), rnd(&[w]));
        }
        t.insert(format!("{p}.mlp.fc1.weight"), rnd(&[inter, w]));
        t.insert(format!("{p}.mlp.fc1.bias"), rnd(&[inter]));
        t.insert(format!("{p}.mlp.fc2.weight"), rnd(&[w, inter]));
        t.insert(format!("{p}.mlp.fc2.bias"), rnd(&[w]));
    }
    t.insert(
        "text_model.final_layer_norm.weight".into(),
        Tensor::ones(w, DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert("text_model.final_layer_norm.bias".into(), rnd(&[w]));
    t.insert("text_projection.weight".into(), rnd(&[proj, w]));
    t.insert(
        "vision_model.embeddings.patch_embedding.weight".into(),
        rnd(&[4]),
    );
    t.insert("logit_scale".into(), rnd(&[1]));
    if let Some((from, to)) = rename {
        let x = t.remove(from).unwrap();
        t.insert(to.into(), x);
    }
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
}

#[test]
fn clip_text_tower_loads_user_weights_and_refuses_a_renamed_key() {
    use nemosplat_model::text::{ClipText, ClipTokenizer};
    let tmp = tempfile::tempdir().unwrap();
    write_clip(tmp.path(), None);
    let tok = ClipTokenizer::load(tmp.path()).unwrap();
    let ids = tok.encode("Fish", 16);
    assert_eq!(
        ids.len(),
        3,
        "<sot> fish</w> <eot> after the merges: {ids:?}"
    );
    let m = ClipText::load(tmp.path()).unwrap();
    assert_eq!(m.dim(), 16, "projection width");
    let a = m.encode("fish").unwrap();
    let norm: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!(
        (norm - 1.0).abs() < 1e-5 && a.iter().all(|x| x.is_finite()),
        "unit, finite"
    );
    assert_eq!(a, m.encode("FISH").unwrap(), "lower-cased");
    assert_ne!(
        a,
        m.encode("rock").unwrap(),
        "different text, different vector"
    );
    let bad = tempfile::tempdir().unwrap();
    write_clip(
        bad.path(),
        Some((
            "text_model.final_layer_norm.weight",
            "text_model.final_layernorm.weight",
        )),
    );
    let e = ClipText::load(bad.path()).unwrap_err().to_string();
    assert!(
        e.contains("missing key `text_model.final_layer_norm.weight`"),
        "{e}"
    );
}
