//! Reports of `nemosplat eval`: per-sequence scores, their averages, `metrics.json` (non-finite
//! values written as the strings `"inf"`, `"-inf"`, `"nan"`, since JSON has no such numbers) and a
//! Markdown table laid out like the paper's Table 1 (ATE, PSNR, SSIM, LPIPS per sequence, then
//! the average).

use serde_json::{json, Value};

/// Scores of one image pair.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageScores {
    pub name: String,
    pub psnr: f64,
    pub ssim: f64,
    pub ssim_skimage: f64,
    pub lpips: Option<f64>,
}

/// Trajectory error summary.
#[derive(Clone, Debug, PartialEq)]
pub struct AteSummary {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub max: f64,
    pub scale: f64,
    pub n_pairs: usize,
}

/// Scores of one sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceScores {
    /// Folder name.
    pub name: String,
    /// Column title (the preset's name for synthetic data).
    pub title: String,
    pub ate: Option<AteSummary>,
    pub images: Vec<ImageScores>,
}

/// Mean of finite-or-infinite values (an infinite PSNR stays infinite); `None` when empty.
pub fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

impl SequenceScores {
    pub fn psnr(&self) -> Option<f64> {
        mean(self.images.iter().map(|i| i.psnr))
    }
    pub fn ssim(&self) -> Option<f64> {
        mean(self.images.iter().map(|i| i.ssim))
    }
    pub fn ssim_skimage(&self) -> Option<f64> {
        mean(self.images.iter().map(|i| i.ssim_skimage))
    }
    pub fn lpips(&self) -> Option<f64> {
        if self.images.iter().any(|i| i.lpips.is_none()) {
            return None;
        }
        mean(self.images.iter().filter_map(|i| i.lpips))
    }
    /// `[ATE RMSE, PSNR, SSIM, LPIPS]`.
    pub fn table_row(&self) -> [Option<f64>; 4] {
        [
            self.ate.as_ref().map(|a| a.rmse),
            self.psnr(),
            self.ssim(),
            self.lpips(),
        ]
    }
}

/// A whole evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct Report {
    pub method: String,
    /// Free-form settings (alignment, split, layer, LPIPS network...).
    pub settings: Value,
    pub sequences: Vec<SequenceScores>,
}

/// A number for JSON; non-finite values become strings.
pub fn json_number(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else if x.is_nan() {
        json!("nan")
    } else if x > 0.0 {
        json!("inf")
    } else {
        json!("-inf")
    }
}

fn opt(x: Option<f64>) -> Value {
    x.map_or(Value::Null, json_number)
}

/// A table cell: `-` for missing, `inf` for infinite values.
pub fn cell(x: Option<f64>, decimals: usize) -> String {
    match x {
        None => "-".into(),
        Some(v) if v.is_nan() => "nan".into(),
        Some(v) if v.is_infinite() => if v > 0.0 { "inf" } else { "-inf" }.into(),
        Some(v) => format!("{v:.decimals$}"),
    }
}

impl Report {
    /// Per-column means over the sequences that have the value.
    pub fn average(&self) -> [Option<f64>; 4] {
        let mut out = [None; 4];
        for (k, o) in out.iter_mut().enumerate() {
            *o = mean(self.sequences.iter().filter_map(|s| s.table_row()[k]));
        }
        out
    }

    /// `metrics.json`.
    pub fn to_json(&self) -> Value {
        let seqs: Vec<Value> = self
            .sequences
            .iter()
            .map(|s| {
                json!({
                    "name": s.name,
                    "title": s.title,
                    "ate": s.ate.as_ref().map(|a| json!({
                        "rmse": json_number(a.rmse),
                        "mean": json_number(a.mean),
                        "median": json_number(a.median),
                        "max": json_number(a.max),
                        "scale": json_number(a.scale),
                        "pairs": a.n_pairs,
                    })),
                    "psnr": opt(s.psnr()),
                    "ssim": opt(s.ssim()),
                    "ssim_skimage": opt(s.ssim_skimage()),
                    "lpips": opt(s.lpips()),
                    "images": s.images.iter().map(|i| json!({
                        "name": i.name,
                        "psnr": json_number(i.psnr),
                        "ssim": json_number(i.ssim),
                        "ssim_skimage": json_number(i.ssim_skimage),
                        "lpips": opt(i.lpips),
                    })).collect::<Vec<_>>(),
                })
            })
            .collect();
        let avg = self.average();
        json!({
            "method": self.method,
            "settings": self.settings,
            "sequences": seqs,
            "average": {
                "ate_rmse": opt(avg[0]),
                "psnr": opt(avg[1]),
                "ssim": opt(avg[2]),
                "lpips": opt(avg[3]),
            },
        })
    }

    /// The Markdown table (Table 1 layout) with a short legend.
    pub fn to_markdown(&self) -> String {
        let mut head = String::from("| Method |");
        let mut sub = String::from("| Metrics |");
        let mut rule = String::from("|---|");
        let mut row = format!("| {} |", self.method);
        let titles = self
            .sequences
            .iter()
            .map(|s| (s.title.clone(), s.table_row()))
            .chain(std::iter::once(("Average".to_string(), self.average())));
        for (title, vals) in titles {
            head.push_str(&format!(" {title} | | | |"));
            sub.push_str(" ATE↓ | PSNR↑ | SSIM↑ | LPIPS↓ |");
            rule.push_str("---:|---:|---:|---:|");
            for (k, v) in vals.iter().enumerate() {
                let d = if k == 1 { 2 } else { 3 };
                row.push_str(&format!(" {} |", cell(*v, d)));
            }
        }
        format!(
            "{head}\n{rule}\n{sub}\n{row}\n\nATE: RMSE of camera positions in the ground truth's units, {}. PSNR / SSIM / LPIPS: mean over {} (SSIM as INRIA 3DGS; LPIPS {}).\n",
            self.settings["alignment"].as_str().unwrap_or("aligned"),
            self.settings["images"].as_str().unwrap_or("the images"),
            self.settings["lpips"].as_str().unwrap_or("-"),
        )
    }
}
