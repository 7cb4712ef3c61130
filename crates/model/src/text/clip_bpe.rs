//! CLIP's byte-level BPE tokenizer (`vocab.json` + `merges.txt`).

use crate::{ModelError, Result};
use std::collections::HashMap;
use std::path::Path;

/// CLIP's byte-level BPE tokenizer (`vocab.json` + `merges.txt` of a Hugging Face CLIP folder):
/// lower case, words split as CLIP's pattern does (letters, single digits, other non-space runs,
/// English contractions), bytes mapped to printable characters, `</w>` marking word ends,
/// `<|startoftext|> ... <|endoftext|>`.
#[derive(Clone, Debug)]
pub struct ClipTokenizer {
    vocab: HashMap<String, u32>,
    ranks: HashMap<(String, String), usize>,
    byte_char: Vec<char>,
    pub sot: u32,
    pub eot: u32,
}

fn bytes_to_unicode() -> Vec<char> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32)
        .chain(0xA1..=0xAC)
        .chain(0xAE..=0xFF)
        .collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    let mut table = vec![' '; 256];
    for (b, c) in bs.iter().zip(&cs) {
        table[*b as usize] = char::from_u32(*c).unwrap_or(' ');
    }
    table
}

fn clip_words(text: &str) -> Vec<String> {
    let t = text.to_lowercase();
    let chars: Vec<char> = t.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        if c.is_whitespace() {
            i += 1;
            continue;
        }
        if c == '\'' {
            let rest: String = chars[i..chars.len().min(i + 3)].iter().collect();
            if let Some(m) = ["'re", "'ve", "'ll", "'s", "'t", "'m", "'d"]
                .iter()
                .find(|m| rest.starts_with(*m))
            {
                out.push(m.to_string());
                i += m.chars().count();
                continue;
            }
        }
        let j = if c.is_alphabetic() {
            let mut j = i;
            while j < chars.len() && chars[j].is_alphabetic() {
                j += 1;
            }
            j
        } else if c.is_numeric() {
            i + 1
        } else {
            let mut j = i;
            while j < chars.len() && !chars[j].is_whitespace() && !chars[j].is_alphanumeric() {
                j += 1;
            }
            j
        };
        out.push(chars[i..j].iter().collect());
        i = j;
    }
    out
}

impl ClipTokenizer {
    /// Reads `vocab.json` and `merges.txt` from `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        let err = |p: &Path, m: String| ModelError::Checkpoint {
            path: p.display().to_string(),
            msg: m,
        };
        let vp = dir.join("vocab.json");
        let vocab: HashMap<String, u32> = std::fs::read_to_string(&vp)
            .map_err(|e| err(&vp, e.to_string()))
            .and_then(|t| serde_json::from_str(&t).map_err(|e| err(&vp, e.to_string())))?;
        let mp = dir.join("merges.txt");
        let merges = std::fs::read_to_string(&mp).map_err(|e| err(&mp, e.to_string()))?;
        let mut ranks = HashMap::new();
        for (i, l) in merges
            .lines()
            .filter(|l| !l.starts_with("#version") && !l.trim().is_empty())
            .enumerate()
        {
            let (a, b) = l
                .split_once(' ')
                .ok_or_else(|| err(&mp, format!("bad merge line {l:?}")))?;
            ranks.insert((a.to_string(), b.to_string()), i);
        }
        let id = |t: &str| {
            vocab
                .get(t)
                .copied()
                .ok_or_else(|| err(&vp, format!("no {t}")))
        };
        Ok(ClipTokenizer {
            sot: id("<|startoftext|>")?,
            eot: id("<|endoftext|>")?,
            vocab,
            ranks,
            byte_char: bytes_to_unicode(),
        })
    }

    fn bpe(&self, word: &str) -> Vec<String> {
        let mut parts: Vec<String> = word
            .bytes()
            .map(|b| self.byte_char[b as usize].to_string())
            .collect();
        if let Some(last) = parts.last_mut() {
            last.push_str("</w>");
        }
        loop {
            let best = parts
                .windows(2)
                .enumerate()
                .filter_map(|(i, w)| {
                    self.ranks
                        .get(&(w[0].clone(), w[1].clone()))
                        .map(|r| (*r, i))
                })
                .min();
            let Some((_, i)) = best else { break };
            let merged = format!("{}{}", parts[i], parts[i + 1]);
            parts.splice(i..i + 2, [merged]);
        }
        parts
    }

    /// Token ids `<|startoftext|> ... <|endoftext|>` (at most `max_len`; unknown pieces dropped).
    pub fn encode(&self, text: &str, max_len: usize) -> Vec<u32> {
        let mut ids = vec![self.sot];
        for w in clip_words(text) {
            ids.extend(
                self.bpe(&w)
                    .iter()
                    .filter_map(|p| self.vocab.get(p).copied()),
            );
        }
        ids.truncate(max_len - 1);
        ids.push(self.eot);
        ids
    }
}
