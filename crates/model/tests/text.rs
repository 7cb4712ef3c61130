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
