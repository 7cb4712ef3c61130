//! A small HTTP/1.1 server for the page (GET and HEAD only, one thread a connection, the
//! connection closed after each answer): the embedded page and vendored scripts, the
//! manifest, the reconstruction's files under `/recon/` and the recorded frames under
//! `/input/K`. A path that leaves the folder (`..`, an absolute part, a link out of it) is
//! refused with 403; a request line or header block over its limit with 400.

use crate::assets;
use crate::manifest::Served;
use crate::{Result, ViewError};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The request line and the whole header block may be at most this long.
const MAX_HEAD: usize = 16 * 1024;

/// An answer: status, content type, body (a HEAD request gets the header alone).
struct Answer {
    status: u16,
    kind: &'static str,
    body: Vec<u8>,
}

impl Answer {
    fn text(status: u16, msg: &str) -> Self {
        Answer {
            status,
            kind: "text/plain; charset=utf-8",
            body: format!("{msg}\n").into_bytes(),
        }
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        _ => "Internal Server Error",
    }
}

/// The content type of a file by its extension.
fn content_type(path: &str) -> &'static str {
    match path
        .rsplit('.')
        .next()
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("json") => "application/json",
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("md" | "txt") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// `rel` (a URL path below `/recon/`, percent-decoded) as a file inside `root`, or why not.
pub fn resolve_inside(root: &Path, rel: &str) -> std::result::Result<PathBuf, u16> {
    let rel_path = Path::new(rel);
    if rel.contains('\\')
        || rel.contains('\0')
        || rel_path
            .components()
            .any(|c| !matches!(c, Component::Normal(_)))
    {
        return Err(403);
    }
    let joined = root.join(rel_path);
    let (Ok(canon_root), Ok(canon)) = (root.canonicalize(), joined.canonicalize()) else {
        return Err(404);
    };
    // A link inside the folder that points out of it is refused too.
    if !canon.starts_with(&canon_root) {
        return Err(403);
    }
    if !canon.is_file() {
        return Err(404);
    }
    Ok(canon)
}

/// `%XX` escapes decoded; `None` when one is malformed or the result is not UTF-8.
fn percent_decode(s: &str) -> Option<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// The answer to `GET path` (query already removed).
fn route(served: &Served, manifest_json: &[u8], path: &str) -> Answer {
    let Some(path) = percent_decode(path) else {
        return Answer::text(400, "malformed escape in the path");
    };
    if path == "/" || path == "/index.html" {
        return Answer {
            status: 200,
            kind: "text/html; charset=utf-8",
            body: assets::INDEX_HTML.as_bytes().to_vec(),
        };
    }
    if path == "/manifest.json" {
        return Answer {
            status: 200,
            kind: "application/json",
            body: manifest_json.to_vec(),
        };
    }
    if let Some(body) = assets::asset(&path) {
        return Answer {
            status: 200,
            kind: content_type(&path),
            body: body.to_vec(),
        };
    }
    if let Some(rel) = path.strip_prefix("/recon/") {
        return match resolve_inside(&served.root, rel) {
            Ok(file) => match read_for_browser(&file) {
                Ok(body) => Answer {
                    status: 200,
                    kind: content_type(rel),
                    body,
                },
                Err(msg) => Answer::text(500, &msg),
            },
            Err(status) => Answer::text(status, "not served"),
        };
    }
    if let Some(k) = path.strip_prefix("/input/") {
        let file = k
            .parse::<usize>()
            .ok()
            .and_then(|k| served.recorded.get(k).cloned().flatten());
        return match file.and_then(|f| std::fs::read(&f).ok().map(|b| (f, b))) {
            Some((f, body)) => Answer {
                status: 200,
                kind: content_type(&f.to_string_lossy()),
                body,
            },
            None => Answer::text(404, "no recorded frame"),
        };
    }
    Answer::text(404, "not found")
}

/// Spark reads spherical harmonics up to degree 3 and refuses a PLY with more; our
/// feed-forward scenes carry degree 4.
const BROWSER_SH_DEGREE: usize = 3;

/// A file's bytes as the browser gets them: a Gaussian PLY of a higher SH degree than
/// [`BROWSER_SH_DEGREE`] re-encoded at that degree (binary, the same Gaussians), anything else
/// as stored.
fn read_for_browser(file: &Path) -> std::result::Result<Vec<u8>, String> {
    let bytes = std::fs::read(file).map_err(|e| format!("{}: cannot read: {e}", file.display()))?;
    if file.extension().and_then(|e| e.to_str()) != Some("ply") {
        return Ok(bytes);
    }
    // The header tells the degree: a large static PLY is passed on without being decoded.
    let degree = nemosplat_splat::ply::sh_degree(file, &bytes).map_err(|e| e.to_string())?;
    if degree <= BROWSER_SH_DEGREE {
        return Ok(bytes);
    }
    let g = nemosplat_splat::ply::parse_ply(file, &bytes).map_err(|e| e.to_string())?;
    nemosplat_splat::ply::encode_ply(
        &g.with_sh_degree(BROWSER_SH_DEGREE),
        nemosplat_splat::ply::PlyFormat::BinaryLittleEndian,
    )
    .map_err(|e| e.to_string())
}

/// Reads the request head (line and headers) up to [`MAX_HEAD`] bytes.
fn read_head(stream: &TcpStream) -> std::result::Result<String, u16> {
    let mut reader = BufReader::new(stream.take(MAX_HEAD as u64 + 1));
    let mut head = String::new();
    loop {
        let mut line = String::new();
        match reader.read_line(&mut line) {
            Ok(0) => return Err(400),
            Ok(_) => {}
            Err(_) => return Err(400),
        }
        head.push_str(&line);
        if head.len() > MAX_HEAD {
            return Err(400);
        }
        if line == "\r\n" || line == "\n" {
            return Ok(head);
        }
    }
}

fn handle(mut stream: TcpStream, served: &Served, manifest_json: &[u8]) -> std::io::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    let (answer, head_only) = match read_head(&stream) {
        Err(status) => (Answer::text(status, "bad request"), false),
        Ok(head) => {
            let first = head.lines().next().unwrap_or_default();
            let mut parts = first.split(' ');
            let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
            let path = target.split(['?', '#']).next().unwrap_or("");
            match method {
                "GET" | "HEAD" if path.starts_with('/') => {
                    (route(served, manifest_json, path), method == "HEAD")
                }
                "GET" | "HEAD" => (Answer::text(400, "bad request target"), false),
                _ => (Answer::text(405, "only GET and HEAD"), false),
            }
        }
    };
    let header = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n",
        answer.status,
        reason(answer.status),
        answer.kind,
        answer.body.len()
    );
    stream.write_all(header.as_bytes())?;
    if !head_only {
        stream.write_all(&answer.body)?;
    }
    stream.flush()
}

/// A bound server, not yet answering.
#[derive(Debug)]
pub struct Server {
    listener: TcpListener,
    served: Arc<Served>,
    manifest_json: Arc<Vec<u8>>,
}

impl Server {
    /// Binds `addr` (port 0: any free port) for `served`.
    pub fn bind(served: Served, addr: SocketAddr) -> Result<Self> {
        let listener = TcpListener::bind(addr)
            .map_err(|e| ViewError::Io(format!("cannot listen on {addr}: {e}")))?;
        let manifest_json = serde_json::to_vec(&served.manifest)
            .map_err(|e| ViewError::Invalid(format!("manifest: {e}")))?;
        Ok(Server {
            listener,
            served: Arc::new(served),
            manifest_json: Arc::new(manifest_json),
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> Result<SocketAddr> {
        self.listener
            .local_addr()
            .map_err(|e| ViewError::Io(format!("listening address: {e}")))
    }

    /// Answers connections until the process ends.
    pub fn run(self) -> Result<()> {
        for conn in self.listener.incoming() {
            let Ok(stream) = conn else { continue };
            let (served, json) = (Arc::clone(&self.served), Arc::clone(&self.manifest_json));
            std::thread::spawn(move || {
                if let Err(e) = handle(stream, &served, &json) {
                    tracing::debug!("connection: {e}");
                }
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    #[test]
    fn paths_out_of_the_folder_are_refused() -> std::result::Result<(), Box<dyn std::error::Error>>
    {
        let tmp = tempfile::tempdir()?;
        let root = tmp.path().join("rec");
        std::fs::create_dir_all(root.join("scene"))?;
        std::fs::write(root.join("scene/a.ply"), b"x")?;
        std::fs::write(tmp.path().join("secret"), b"s")?;
        assert!(
            resolve_inside(&root, "scene/a.ply").is_ok(),
            "a file inside"
        );
        for bad in [
            "../secret",
            "scene/../../secret",
            "/etc/passwd",
            "scene\\..\\..\\secret",
            "./scene/a.ply",
        ] {
            assert_eq!(resolve_inside(&root, bad), Err(403), "{bad}");
        }
        assert_eq!(
            resolve_inside(&root, "scene/none.ply"),
            Err(404),
            "a missing file"
        );
        assert_eq!(
            resolve_inside(&root, "scene"),
            Err(404),
            "a folder is not served"
        );
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(tmp.path().join("secret"), root.join("link"))?;
            assert_eq!(
                resolve_inside(&root, "link"),
                Err(403),
                "a link out of the folder"
            );
        }
        Ok(())
    }

    #[test]
    fn escapes_are_decoded_and_malformed_ones_refused() {
        assert_eq!(
            percent_decode("/recon/a%20b.png").as_deref(),
            Some("/recon/a b.png")
        );
        assert_eq!(percent_decode("/%2e%2e/x").as_deref(), Some("/../x"));
        assert_eq!(percent_decode("/bad%zz"), None);
        assert_eq!(percent_decode("/cut%4"), None);
        assert_eq!(percent_decode("/notutf8%ff"), None);
    }
}
