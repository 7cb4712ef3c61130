//! Frame sources for `reconstruct` and the loaders: a sequence folder (docs/DATASET.md), a plain
//! folder of images (real footage; with COLMAP poses when it ships a `sparse/` model, as the
//! SeaThru-NeRF scenes do), or a video file decoded by the **system ffmpeg** (`ffmpeg`/`ffprobe`
//! on `PATH`; Debian's package). ffmpeg is used because it decodes every codec and B-frame
//! stream marine cameras produce; pure-Rust H.264 decoders fail on B-frames.

use crate::error::{DataError, Result};
use crate::format::{Layer, Sequence};
use crate::io::{self, RgbImage};
use crate::poses::{self, ColmapModel};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// File extensions read as still images (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// One decoded frame.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in the source (before any stride).
    pub index: usize,
    /// File stem, or `frame_NNNNNN` for video.
    pub name: String,
    /// Seconds from the first frame.
    pub stamp: f64,
    pub rgb: RgbImage,
}

/// Which frames to take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameSelect {
    /// Keep one frame in `stride` (>= 1).
    pub stride: usize,
    /// Stop after this many kept frames.
    pub max_frames: Option<usize>,
}

impl Default for FrameSelect {
    fn default() -> Self {
        FrameSelect {
            stride: 1,
            max_frames: None,
        }
    }
}

impl FrameSelect {
    fn keeps(&self, i: usize, kept: usize) -> (bool, bool) {
        let done = self.max_frames.is_some_and(|m| kept >= m);
        (!done && i.is_multiple_of(self.stride.max(1)), done)
    }
}

/// What an input path turned out to be.
#[derive(Debug)]
pub enum Input {
    /// A NemoSplat sequence folder; its `images/` are the frames.
    Sequence(Box<Sequence>),
    /// A folder of images in name order (natural order: `img2` before `img10`), with the COLMAP
    /// model found beside them, if any.
    Images {
        dir: PathBuf,
        files: Vec<PathBuf>,
        colmap: Option<ColmapModel>,
        /// The frames' timestamps (s): the enclosing sequence's when the folder is a sequence's
        /// `images/` and every name is one of its frames, `i / fps` after [`Input::with_fps`],
        /// else the frame index (1 fps).
        stamps: Vec<f64>,
    },
    /// A video file.
    Video(VideoInfo),
}

/// Stream properties read with ffprobe.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoInfo {
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    /// Frames per second (`avg_frame_rate`).
    pub fps: f64,
}

impl Input {
    /// Detects the kind of `path`: a file is a video; a folder with `sequence.json` a sequence; a
    /// folder with `images/` (and perhaps `sparse/0/` or `sparse/`) a COLMAP-style scene; any
    /// other folder a plain image folder.
    pub fn open(path: &Path) -> Result<Input> {
        if path.is_file() {
            return Ok(Input::Video(probe_video(path)?));
        }
        if !path.is_dir() {
            return Err(DataError::format(path, "no such file or folder"));
        }
        if Sequence::is_sequence(path) {
            return Ok(Input::Sequence(Box::new(Sequence::open(path)?)));
        }
        let images = path.join("images");
        let (dir, colmap) = if images.is_dir() {
            let model = ["sparse/0", "sparse"]
                .iter()
                .map(|s| path.join(s))
                .find(|d| d.join("images.txt").is_file());
            let colmap = match model {
                Some(d) => Some(poses::read_colmap_text(&d)?),
                None => None,
            };
            (images, colmap)
        } else {
            (path.to_path_buf(), None)
        };
        let files = list_images(&dir)?;
        if files.is_empty() {
            return Err(DataError::format(
                &dir,
                format!("no images ({}) in this folder", IMAGE_EXTENSIONS.join(", ")),
            ));
        }
        let stamps = sequence_stamps(&dir, &files)
            .unwrap_or_else(|| (0..files.len()).map(|i| i as f64).collect());
        Ok(Input::Images {
            dir,
            files,
            colmap,
            stamps,
        })
    }

    /// Reads the selected frames, in order, calling `each` for every one (video frames are
    /// streamed: memory stays at one frame). The first error, the input's or `each`'s, stops the
    /// reading and is returned as it is (`E`: the caller's error type).
    pub fn for_each_frame<E: From<DataError>>(
        &self,
        select: FrameSelect,
        mut each: impl FnMut(Frame) -> std::result::Result<(), E>,
    ) -> std::result::Result<usize, E> {
        let mut kept = 0;
        match self {
            Input::Sequence(seq) => {
                for i in 0..seq.len() {
                    let (keep, done) = select.keeps(i, kept);
                    if done {
                        break;
                    }
                    if keep {
                        let f = &seq.meta.frames[i];
                        each(Frame {
                            index: i,
                            name: f.name.clone(),
                            stamp: f.stamp,
                            rgb: seq.rgb(Layer::Images, i)?,
                        })?;
                        kept += 1;
                    }
                }
            }
            Input::Images { files, stamps, .. } => {
                let mut size = None;
                for (i, p) in files.iter().enumerate() {
                    let (keep, done) = select.keeps(i, kept);
                    if done {
                        break;
                    }
                    if !keep {
                        continue;
                    }
                    let rgb = io::read_rgb(p)?;
                    match size {
                        None => size = Some((rgb.width, rgb.height, p.clone())),
                        Some((w, h, ref first)) if (w, h) != (rgb.width, rgb.height) => {
                            return Err(DataError::format(
                                p,
                                format!(
                                    "image is {}x{} but {} is {w}x{h}: all frames must have one size",
                                    rgb.width,
                                    rgb.height,
                                    first.display()
                                ),
                            )
                            .into())
                        }
                        _ => {}
                    }
                    each(Frame {
                        index: i,
                        name: stem(p),
                        stamp: stamps[i],
                        rgb,
                    })?;
                    kept += 1;
                }
            }
            Input::Video(info) => {
                kept = decode_video(info, select, &mut each)?;
            }
        }
        if kept == 0 {
            return Err(DataError::Invalid(format!(
                "{}: no frames selected",
                self.path().display()
            ))
            .into());
        }
        Ok(kept)
    }

    /// Timestamps `i / fps` for every frame of an image folder or a video (a sequence folder
    /// keeps its own; asking to change them is refused).
    pub fn with_fps(self, fps: f64) -> Result<Input> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(DataError::Invalid(format!(
                "--fps {fps}: must be a positive number of frames per second"
            )));
        }
        match self {
            Input::Sequence(s) => Err(DataError::format(
                &s.root,
                "a sequence folder has its own timestamps (sequence.json); --fps is for image folders and videos",
            )),
            Input::Images {
                dir, files, colmap, ..
            } => {
                let stamps = (0..files.len()).map(|i| i as f64 / fps).collect();
                Ok(Input::Images {
                    dir,
                    files,
                    colmap,
                    stamps,
                })
            }
            Input::Video(mut info) => {
                info.fps = fps;
                Ok(Input::Video(info))
            }
        }
    }

    /// The path the input was opened from.
    pub fn path(&self) -> &Path {
        match self {
            Input::Sequence(s) => &s.root,
            Input::Images { dir, .. } => dir,
            Input::Video(v) => &v.path,
        }
    }
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Compares names so that digit runs compare as numbers (`f2.png` < `f10.png`).
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return std::cmp::Ordering::Equal,
            (None, _) => return std::cmp::Ordering::Less,
            (_, None) => return std::cmp::Ordering::Greater,
            (Some(c), Some(d)) if c.is_ascii_digit() && d.is_ascii_digit() => {
                let nx = x.iter().take_while(|c| c.is_ascii_digit()).count();
                let ny = y.iter().take_while(|c| c.is_ascii_digit()).count();
                let (dx, dy) = (&x[..nx], &y[..ny]);
                let tx = dx.iter().skip_while(|&&c| c == b'0').count();
                let ty = dy.iter().skip_while(|&&c| c == b'0').count();
                let o = tx
                    .cmp(&ty)
                    .then_with(|| dx[nx - tx..].cmp(&dy[ny - ty..]))
                    .then_with(|| nx.cmp(&ny));
                if o.is_ne() {
                    return o;
                }
                x = &x[nx..];
                y = &y[ny..];
            }
            (Some(c), Some(d)) => {
                if c != d {
                    return c.cmp(d);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

/// The image files of `dir` in natural name order (hidden files skipped).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut files = Vec::new();
    for e in rd {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        let ext_ok = p
            .extension()
            .map(|x| x.to_string_lossy().to_ascii_lowercase())
            .is_some_and(|x| IMAGE_EXTENSIONS.contains(&x.as_str()));
        if p.is_file() && ext_ok && !name.starts_with('.') {
            files.push(p);
        }
    }
    files.sort_by(|a, b| natural_cmp(&stem(a), &stem(b)).then_with(|| a.cmp(b)));
    Ok(files)
}

fn run_tool(path: &Path, cmd: &mut Command, what: &str) -> Result<Vec<u8>> {
    let out = cmd.output().map_err(|e| DataError::Ffmpeg {
        path: path.to_path_buf(),
        msg: format!("cannot run {what} ({e}); install the system package (Debian: ffmpeg)"),
    })?;
    if !out.status.success() {
        return Err(DataError::Ffmpeg {
            path: path.to_path_buf(),
            msg: format!(
                "{what} failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        });
    }
    Ok(out.stdout)
}

/// Reads size and frame rate of the first video stream with ffprobe.
pub fn probe_video(path: &Path) -> Result<VideoInfo> {
    let out = run_tool(
        path,
        Command::new("ffprobe")
            .args(["-v", "error", "-select_streams", "v:0"])
            .args(["-show_entries", "stream=width,height,avg_frame_rate"])
            .args(["-of", "json"])
            .arg(path),
        "ffprobe",
    )?;
    let v: serde_json::Value = serde_json::from_slice(&out)
        .map_err(|e| DataError::format(path, format!("unreadable ffprobe output: {e}")))?;
    let s = v["streams"]
        .get(0)
        .ok_or_else(|| DataError::format(path, "no video stream"))?;
    let dim = |k: &str| s[k].as_u64().filter(|&d| d > 0).map(|d| d as usize);
    let (Some(width), Some(height)) = (dim("width"), dim("height")) else {
        return Err(DataError::format(path, "video stream without a size"));
    };
    crate::format::check_image_size(path, width, height)?;
    let fps = s["avg_frame_rate"]
        .as_str()
        .and_then(|r| {
            let (a, b) = r.split_once('/')?;
            let (a, b) = (a.parse::<f64>().ok()?, b.parse::<f64>().ok()?);
            (b > 0.0 && a > 0.0).then_some(a / b)
        })
        .unwrap_or(30.0);
    Ok(VideoInfo {
        path: path.to_path_buf(),
        width,
        height,
        fps,
    })
}

fn decode_video<E: From<DataError>>(
    info: &VideoInfo,
    select: FrameSelect,
    each: &mut dyn FnMut(Frame) -> std::result::Result<(), E>,
) -> std::result::Result<usize, E> {
    let path = &info.path;
    // -noautorotate: frames come out in the stored size, the one ffprobe reported.
    let mut child = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-noautorotate", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| DataError::Ffmpeg {
            path: path.clone(),
            msg: format!("cannot run ffmpeg ({e}); install the system package (Debian: ffmpeg)"),
        })?;
    let mut stdout = child.stdout.take().ok_or_else(|| DataError::Ffmpeg {
        path: path.clone(),
        msg: "no output pipe".into(),
    })?;
    let frame_bytes = info.width * info.height * 3;
    let mut buf = vec![0u8; frame_bytes];
    let (mut i, mut kept) = (0usize, 0usize);
    let mut result = Ok(());
    loop {
        let (keep, done) = select.keeps(i, kept);
        if done {
            break;
        }
        match read_full(&mut stdout, &mut buf) {
            Ok(0) => break,
            Ok(n) if n < frame_bytes => {
                result = Err(DataError::format(
                    path,
                    format!("frame {i} truncated ({n} of {frame_bytes} bytes)"),
                )
                .into());
                break;
            }
            Ok(_) => {}
            Err(e) => {
                result = Err(DataError::io(path, e).into());
                break;
            }
        }
        if keep {
            let frame = Frame {
                index: i,
                name: format!("frame_{i:06}"),
                stamp: i as f64 / info.fps,
                rgb: RgbImage::from_u8(info.width, info.height, &buf),
            };
            if let Err(e) = each(frame) {
                result = Err(e);
                break;
            }
            kept += 1;
        }
        i += 1;
    }
    drop(stdout);
    let mut err = String::new();
    if let Some(mut s) = child.stderr.take() {
        let _ = s.read_to_string(&mut err);
    }
    let status = child.wait().map_err(|e| DataError::io(path, e))?;
    result?;
    finish_decode(path, &status, &err, select, kept).map_err(E::from)
}

/// The decoder's exit judged: stopping early closes the pipe, which ffmpeg reports as a failure.
fn finish_decode(
    path: &Path,
    status: &std::process::ExitStatus,
    err: &str,
    select: FrameSelect,
    kept: usize,
) -> Result<usize> {
    let stopped_early = select.max_frames.is_some_and(|m| kept >= m);
    if !status.success() && !stopped_early {
        return Err(DataError::Ffmpeg {
            path: path.to_path_buf(),
            msg: format!("decoding failed: {}", err.trim()),
        });
    }
    Ok(kept)
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// The timestamps of `files` when `dir` is the `images/` folder of a sequence that lists every
/// one of them by name (what `reconstruct SEQ/images` should keep: the sequence's time base).
fn sequence_stamps(dir: &Path, files: &[PathBuf]) -> Option<Vec<f64>> {
    let parent = dir.parent()?;
    if dir.file_name()? != "images" || !Sequence::is_sequence(parent) {
        return None;
    }
    let seq = Sequence::open(parent).ok()?;
    let by_name: std::collections::HashMap<&str, f64> = seq
        .meta
        .frames
        .iter()
        .map(|f| (f.name.as_str(), f.stamp))
        .collect();
    files
        .iter()
        .map(|p| by_name.get(stem(p).as_str()).copied())
        .collect()
}
