//! BERT's uncased WordPiece tokenizer (basic tokenizer for Latin text, then greedy longest-match
//! WordPiece), as all-MiniLM-L6-v2's `tokenizer.json` specifies.

use crate::{ModelError, Result};
use std::collections::HashMap;
use std::path::Path;

/// BERT's uncased WordPiece tokenizer.
#[derive(Clone, Debug)]
pub struct WordPiece {
    vocab: HashMap<String, u32>,
    pub cls: u32,
    pub sep: u32,
    pub unk: u32,
}

fn strip_accent(c: char) -> char {
    match c {
        'à'..='å' => 'a',
        'ç' => 'c',
        'è'..='ë' => 'e',
        'ì'..='ï' => 'i',
        'ñ' => 'n',
        'ò'..='ö' | 'ø' => 'o',
        'ù'..='ü' => 'u',
        'ý' | 'ÿ' => 'y',
        _ => c,
    }
}

fn is_cjk(c: char) -> bool {
    matches!(c as u32, 0x4E00..=0x9FFF | 0x3400..=0x4DBF | 0x20000..=0x2A6DF | 0xF900..=0xFAFF | 0x2F800..=0x2FA1F)
}

fn is_punct(c: char) -> bool {
    c.is_ascii_punctuation()
        || matches!(c as u32, 0x2000..=0x206F | 0x3000..=0x303F | 0xFF01..=0xFF0F)
}

impl WordPiece {
    /// Reads `vocab.txt` (one token a line, the line number is the id).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Checkpoint {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
        let vocab: HashMap<String, u32> = text
            .lines()
            .enumerate()
            .map(|(i, l)| (l.to_string(), i as u32))
            .collect();
        let id = |t: &str| {
            vocab.get(t).copied().ok_or_else(|| ModelError::Checkpoint {
                path: path.display().to_string(),
                msg: format!("vocabulary has no {t}"),
            })
        };
        Ok(WordPiece {
            cls: id("[CLS]")?,
            sep: id("[SEP]")?,
            unk: id("[UNK]")?,
            vocab,
        })
    }

    /// Words of BERT's basic tokenizer.
    pub fn basic(text: &str) -> Vec<String> {
        let mut words = Vec::new();
        let mut cur = String::new();
        let flush = |cur: &mut String, words: &mut Vec<String>| {
            if !cur.is_empty() {
                words.push(std::mem::take(cur));
            }
        };
        for c in text.chars() {
            if c.is_control() && !c.is_whitespace() || c == '\u{fffd}' || c == '\0' {
                continue;
            }
            if c.is_whitespace() {
                flush(&mut cur, &mut words);
            } else if is_punct(c) || is_cjk(c) {
                flush(&mut cur, &mut words);
                words.push(c.to_string());
            } else {
                for l in c.to_lowercase() {
                    cur.push(strip_accent(l));
                }
            }
        }
        flush(&mut cur, &mut words);
        words
    }

    /// Token ids `[CLS] pieces... [SEP]` (at most `max_len`).
    pub fn encode(&self, text: &str, max_len: usize) -> Vec<u32> {
        let mut ids = vec![self.cls];
        for w in Self::basic(text) {
            let chars: Vec<char> = w.chars().collect();
            if chars.len() > 100 {
                ids.push(self.unk);
                continue;
            }
            let mut pieces = Vec::new();
            let mut start = 0;
            let mut bad = false;
            while start < chars.len() {
                let mut end = chars.len();
                let mut found = None;
                while start < end {
                    let sub: String = chars[start..end].iter().collect();
                    let sub = if start > 0 { format!("##{sub}") } else { sub };
                    if let Some(&id) = self.vocab.get(&sub) {
                        found = Some(id);
                        break;
                    }
                    end -= 1;
                }
                match found {
                    Some(id) => {
                        pieces.push(id);
                        start = end;
                    }
                    None => {
                        bad = true;
                        break;
                    }
                }
            }
            if bad {
                ids.push(self.unk);
            } else {
                ids.extend(pieces);
            }
        }
        ids.truncate(max_len - 1);
        ids.push(self.sep);
        ids
    }
}
