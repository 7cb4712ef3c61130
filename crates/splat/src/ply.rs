//! INRIA 3DGS PLY files (graphdeco-inria `GaussianModel.save_ply` layout), SH degree 0 to 4, ASCII,
//! binary little- and big-endian (`shared/fixtures/ply/README.md`). Properties are located by name,
//! `f_rest_*` sorted by suffix and mapped channel-major to `[N, K, 3]`:
//! `sh[n, k, c] = f_rest_{c*(K-1) + (k-1)}`. Stored values are the raw parameters.

use crate::atomic_write::write_atomic;
use crate::error::{Result, SplatError};
use crate::gaussians::{num_sh_coeffs, Gaussians, MAX_SH_DEGREE};
use std::collections::HashMap;
use std::path::Path;

/// Body encoding of a PLY file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PlyFormat {
    Ascii,
    #[default]
    BinaryLittleEndian,
    BinaryBigEndian,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            ScalarType::I8 => b[0] as i8 as f64,
            ScalarType::U8 => b[0] as f64,
            ScalarType::I16 => rd!(i16, 2),
            ScalarType::U16 => rd!(u16, 2),
            ScalarType::I32 => rd!(i32, 4),
            ScalarType::U32 => rd!(u32, 4),
            ScalarType::F32 => rd!(f32, 4),
            ScalarType::F64 => rd!(f64, 8),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    props: Vec<(String, ScalarType)>,
    has_list: bool,
}

struct Header {
    format: PlyFormat,
    elements: Vec<Element>,
    body_start: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let err = |m: String| SplatError::file(path, m);
    let end = find_subslice(bytes, b"end_header")
        .ok_or_else(|| err("not a PLY file: no `end_header` line".into()))?;
    let mut body_start = end + "end_header".len();
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) != Some(&b'\n') {
        return Err(err("`end_header` is not followed by a newline".into()));
    }
    body_start += 1;
    let text = std::str::from_utf8(&bytes[..end])
        .map_err(|_| err("PLY header is not valid ASCII".into()))?;
    let mut lines = text.lines().map(|l| l.trim_end_matches('\r'));
    if lines.next().map(str::trim) != Some("ply") {
        return Err(err("not a PLY file: the first line is not `ply`".into()));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (ln, line) in lines.enumerate() {
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _v] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLittleEndian,
                    "binary_big_endian" => PlyFormat::BinaryBigEndian,
                    other => return Err(err(format!("unknown PLY format `{other}`"))),
                })
            }
            ["element", name, count] => {
                let count = count
                    .parse::<usize>()
                    .map_err(|_| err(format!("element `{name}` has a bad count `{count}`")))?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                    has_list: false,
                });
            }
            ["property", "list", _, _, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| err(format!("property `{name}` before any element")))?;
                el.has_list = true;
            }
            ["property", ty, name] => {
                let t = ScalarType::parse(ty)
                    .ok_or_else(|| err(format!("property `{name}` has unknown type `{ty}`")))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| err(format!("property `{name}` before any element")))?;
                el.props.push((name.to_string(), t));
            }
            _ => {
                return Err(err(format!(
                    "cannot parse header line {}: `{line}`",
                    ln + 2
                )))
            }
        }
    }
    let format = format.ok_or_else(|| err("PLY header has no `format` line".into()))?;
    Ok(Header {
        format,
        elements,
        body_start,
    })
}

fn find_subslice(h: &[u8], n: &[u8]) -> Option<usize> {
    h.windows(n.len()).position(|w| w == n)
}

/// Reads a 3DGS PLY file.
pub fn read_ply(path: &Path) -> Result<Gaussians<f32>> {
    let bytes = std::fs::read(path).map_err(|source| SplatError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_ply(path, &bytes)
}

/// Parses the bytes of a 3DGS PLY file; `path` is only used in error messages.
/// The SH degree of the Gaussian PLY `bytes` (named `path` in errors), from its header alone.
pub fn sh_degree(path: &Path, bytes: &[u8]) -> Result<usize> {
    let h = parse_header(path, bytes)?;
    let vertex = h
        .elements
        .iter()
        .find(|e| e.name == "vertex")
        .ok_or_else(|| SplatError::file(path, "no `vertex` element"))?;
    Ok(columns(path, vertex)?.degree)
}

pub fn parse_ply(path: &Path, bytes: &[u8]) -> Result<Gaussians<f32>> {
    let err = |m: String| SplatError::file(path, m);
    let h = parse_header(path, bytes)?;
    let vi = h
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| err("no `vertex` element".into()))?;
    let vertex = &h.elements[vi];
    if vertex.has_list {
        return Err(err(
            "the `vertex` element has a list property; 3DGS files have none".into(),
        ));
    }
    let Columns {
        pos,
        dc,
        opac,
        scl,
        rot,
        rest,
        degree,
    } = columns(path, vertex)?;
    let n = vertex.count;
    let np = vertex.props.len();
    let rows = match h.format {
        PlyFormat::Ascii => ascii_rows(path, bytes, &h, vi)?,
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            binary_rows(path, bytes, &h, vi)?
        }
    };
    let get = |r: usize, c: usize| -> Result<f32> {
        let v = rows[r * np + c] as f32;
        if !v.is_finite() {
            return Err(err(format!(
                "vertex {r}: property `{}` is not finite ({v})",
                vertex.props[c].0
            )));
        }
        Ok(v)
    };
    let k = num_sh_coeffs(degree);
    let mut g = Gaussians {
        means: Vec::with_capacity(3 * n),
        quats_wxyz: Vec::with_capacity(4 * n),
        log_scales: Vec::with_capacity(3 * n),
        opacity_logits: Vec::with_capacity(n),
        sh: vec![0.0; n * k * 3],
        sh_degree: degree,
    };
    for r in 0..n {
        for &c in &pos {
            g.means.push(get(r, c)?);
        }
        for &c in &rot {
            g.quats_wxyz.push(get(r, c)?);
        }
        for &c in &scl {
            g.log_scales.push(get(r, c)?);
        }
        g.opacity_logits.push(get(r, opac)?);
        for ch in 0..3 {
            g.sh[r * k * 3 + ch] = get(r, dc[ch])?;
            for kk in 1..k {
                let (_, col) = rest[ch * (k - 1) + (kk - 1)];
                g.sh[r * k * 3 + kk * 3 + ch] = get(r, col)?;
            }
        }
    }
    Ok(g)
}

/// Where the INRIA properties sit in a vertex row, and the SH degree their count gives.
struct Columns {
    pos: [usize; 3],
    dc: [usize; 3],
    opac: usize,
    scl: [usize; 3],
    rot: [usize; 4],
    /// `(k, column)` of `f_rest_k`, sorted by `k`.
    rest: Vec<(usize, usize)>,
    degree: usize,
}

fn columns(path: &Path, vertex: &Element) -> Result<Columns> {
    let err = |m: String| SplatError::file(path, m);
    let index: HashMap<&str, usize> = vertex
        .props
        .iter()
        .enumerate()
        .map(|(i, (n, _))| (n.as_str(), i))
        .collect();
    let need = |name: &str| -> Result<usize> {
        index
            .get(name)
            .copied()
            .ok_or_else(|| err(format!("missing vertex property `{name}`")))
    };
    let pos = [need("x")?, need("y")?, need("z")?];
    let dc = [need("f_dc_0")?, need("f_dc_1")?, need("f_dc_2")?];
    let opac = need("opacity")?;
    let scl = [need("scale_0")?, need("scale_1")?, need("scale_2")?];
    let rot = [
        need("rot_0")?,
        need("rot_1")?,
        need("rot_2")?,
        need("rot_3")?,
    ];
    let mut rest: Vec<(usize, usize)> = Vec::new();
    for (i, (n, _)) in vertex.props.iter().enumerate() {
        if let Some(s) = n.strip_prefix("f_rest_") {
            let k = s
                .parse::<usize>()
                .map_err(|_| err(format!("property `{n}` has a non-integer suffix")))?;
            rest.push((k, i));
        }
    }
    rest.sort_unstable();
    for (j, (k, _)) in rest.iter().enumerate() {
        if *k != j {
            return Err(err(format!(
                "f_rest properties are not contiguous: expected `f_rest_{j}`, found `f_rest_{k}`"
            )));
        }
    }
    let degree = (0..=MAX_SH_DEGREE)
        .find(|&d| 3 * (num_sh_coeffs(d) - 1) == rest.len())
        .ok_or_else(|| {
            err(format!(
                "{} f_rest properties match no SH degree (0, 9, 24, 45 or 72 expected)",
                rest.len()
            ))
        })?;
    Ok(Columns {
        pos,
        dc,
        opac,
        scl,
        rot,
        rest,
        degree,
    })
}

/// The vertex rows of an ASCII body as f64 `[n, props]`, allocated only once the body can
/// hold them (a header's count is not trusted).
fn ascii_rows(path: &Path, bytes: &[u8], h: &Header, vi: usize) -> Result<Vec<f64>> {
    let err = |m: String| SplatError::file(path, m);
    let vertex = &h.elements[vi];
    let (n, np) = (vertex.count, vertex.props.len());
    let text = std::str::from_utf8(&bytes[h.body_start..])
        .map_err(|_| err("ASCII body is not valid text".into()))?;
    let mut toks = text.split_ascii_whitespace();
    // Elements before the vertex element would have to be skipped token by token.
    let mut skip = 0usize;
    for e in &h.elements[..vi] {
        if e.has_list {
            return Err(err(format!(
                "element `{}` with list properties precedes `vertex`",
                e.name
            )));
        }
        skip += e.count * e.props.len();
    }
    for _ in 0..skip {
        toks.next();
    }
    // An ASCII value takes at least one character and a separator.
    let body = bytes.len().saturating_sub(h.body_start);
    if n.checked_mul(2 * np).is_none_or(|need| need > body + 1) {
        return Err(err(format!(
            "truncated (or a lying header): the header claims {n} vertices of {np} values, \
             the body has {body} bytes"
        )));
    }
    let mut rows = vec![0f64; n * np];
    for r in 0..n {
        for (c, (name, _)) in vertex.props.iter().enumerate() {
            let t = toks.next().ok_or_else(|| {
                err(format!(
                    "truncated: vertex {r} of {n} has no value for property `{name}`"
                ))
            })?;
            rows[r * np + c] = t.parse::<f64>().map_err(|_| {
                err(format!(
                    "vertex {r}: property `{name}` has an unparsable value `{t}`"
                ))
            })?;
        }
    }
    Ok(rows)
}

/// The vertex rows of a binary body as f64 `[n, props]`, its length checked first.
fn binary_rows(path: &Path, bytes: &[u8], h: &Header, vi: usize) -> Result<Vec<f64>> {
    let err = |m: String| SplatError::file(path, m);
    let vertex = &h.elements[vi];
    let (n, np) = (vertex.count, vertex.props.len());
    let big = h.format == PlyFormat::BinaryBigEndian;
    let mut off = h.body_start;
    for e in &h.elements[..vi] {
        if e.has_list {
            return Err(err(format!(
                "element `{}` with list properties precedes `vertex`",
                e.name
            )));
        }
        off += e.count * e.props.iter().map(|p| p.1.size()).sum::<usize>();
    }
    let row_bytes: usize = vertex.props.iter().map(|p| p.1.size()).sum();
    let need_bytes = n.saturating_mul(row_bytes);
    let have = bytes.len().saturating_sub(off);
    if have < need_bytes {
        let r = have / row_bytes.max(1);
        let mut col_off = have - r * row_bytes;
        let mut prop = vertex
            .props
            .first()
            .map(|p| p.0.clone())
            .unwrap_or_default();
        for (name, t) in &vertex.props {
            if col_off < t.size() {
                prop = name.clone();
                break;
            }
            col_off -= t.size();
        }
        return Err(err(format!(
            "truncated: {n} vertices need {need_bytes} bytes after the header, the file has {have}; \
             vertex {r} ends inside property `{prop}`"
        )));
    }
    let mut rows = vec![0f64; n * np];
    for r in 0..n {
        let mut o = off + r * row_bytes;
        for (c, (_, t)) in vertex.props.iter().enumerate() {
            rows[r * np + c] = t.read(&bytes[o..], big);
            o += t.size();
        }
    }
    Ok(rows)
}

/// The INRIA property names in file order for an SH degree.
pub fn property_names(degree: usize) -> Vec<String> {
    let mut v: Vec<String> = [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for i in 0..3 * (num_sh_coeffs(degree) - 1) {
        v.push(format!("f_rest_{i}"));
    }
    v.push("opacity".into());
    for i in 0..3 {
        v.push(format!("scale_{i}"));
    }
    for i in 0..4 {
        v.push(format!("rot_{i}"));
    }
    v
}

/// Gaussian `i`'s INRIA row ([`for_each_row_value`]) as a `Vec`.
fn row(g: &Gaussians<f32>, i: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(17 + 3 * (g.num_coeffs() - 1));
    for_each_row_value(g, i, &mut |x| v.push(x));
    v
}

/// Encodes Gaussians as an INRIA PLY file.
pub fn encode_ply(g: &Gaussians<f32>, format: PlyFormat) -> Result<Vec<u8>> {
    encode_ply_with(g, format, &[])
}

/// Encodes Gaussians as an INRIA PLY file with extra per-Gaussian float properties appended
/// after the INRIA ones (e.g. the temporal centre and scale of a 4D file).
pub fn encode_ply_with(
    g: &Gaussians<f32>,
    format: PlyFormat,
    extra: &[(&str, &[f32])],
) -> Result<Vec<u8>> {
    let (header, props) = ply_header(g, format, extra)?;
    let mut bytes = header.into_bytes();
    match format {
        PlyFormat::Ascii => {
            for i in 0..g.len() {
                let mut r = row(g, i);
                r.extend(extra.iter().map(|(_, v)| v[i]));
                // `{}` prints the shortest decimal that parses back to the same f32: lossless.
                let line: Vec<String> = r.iter().map(|v| format!("{v}")).collect();
                bytes.extend_from_slice(line.join(" ").as_bytes());
                bytes.push(b'\n');
            }
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            encode_binary_rows(g, extra, props, 0..g.len(), &mut bytes, binary_of(format));
        }
    }
    Ok(bytes)
}

/// The header of [`encode_ply_with`] and the number of properties a row; checks `g` and `extra`.
fn ply_header(
    g: &Gaussians<f32>,
    format: PlyFormat,
    extra: &[(&str, &[f32])],
) -> Result<(String, usize)> {
    g.validate()?;
    if let Some((name, v)) = extra.iter().find(|(_, v)| v.len() != g.len()) {
        return Err(SplatError::shape(
            &format!("extra property {name}"),
            g.len(),
            v.len(),
        ));
    }
    let mut names = property_names(g.sh_degree);
    names.extend(extra.iter().map(|(n, _)| n.to_string()));
    let fmt = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::BinaryBigEndian => "binary_big_endian",
    };
    let mut out = format!("ply\nformat {fmt} 1.0\nelement vertex {}\n", g.len());
    for n in &names {
        out.push_str(&format!("property float {n}\n"));
    }
    out.push_str("end_header\n");
    Ok((out, names.len()))
}

/// The byte order of a binary format (little-endian for ASCII, which has none).
fn binary_of(format: PlyFormat) -> fn(f32) -> [u8; 4] {
    match format {
        PlyFormat::BinaryBigEndian => f32::to_be_bytes,
        _ => f32::to_le_bytes,
    }
}

/// Rows a chunk when [`write_ply_with`] streams a binary file (~23 MB at SH degree 4).
const PLY_CHUNK_ROWS: usize = 1 << 16;

/// Writes [`encode_ply_with`]'s bytes to `path` atomically; binary files are encoded and
/// written a chunk of rows at a time, so a 1 M-Gaussian file never sits in memory whole.
pub fn write_ply_with(
    path: &Path,
    g: &Gaussians<f32>,
    format: PlyFormat,
    extra: &[(&str, &[f32])],
) -> Result<()> {
    if format == PlyFormat::Ascii {
        let bytes =
            encode_ply_with(g, format, extra).map_err(|e| SplatError::file(path, e.to_string()))?;
        return write_atomic(path, &bytes);
    }
    let (header, props) =
        ply_header(g, format, extra).map_err(|e| SplatError::file(path, e.to_string()))?;
    crate::atomic_write::write_atomic_with(path, |f| {
        f.write_all(header.as_bytes())?;
        let mut buf = Vec::new();
        let mut start = 0;
        while start < g.len() {
            let end = (start + PLY_CHUNK_ROWS).min(g.len());
            buf.clear();
            encode_binary_rows(g, extra, props, start..end, &mut buf, binary_of(format));
            f.write_all(&buf)?;
            start = end;
        }
        Ok(())
    })
}

/// Appends the binary rows `rows` of `g` (and `extra`), `props` floats each, to `bytes`: the
/// bytes of [`row`] one after the other, written in parallel into a buffer sized up front
/// (growing it, and a `Vec` a row, cost more than the encoding).
fn encode_binary_rows(
    g: &Gaussians<f32>,
    extra: &[(&str, &[f32])],
    props: usize,
    rows: std::ops::Range<usize>,
    bytes: &mut Vec<u8>,
    to_bytes: fn(f32) -> [u8; 4],
) {
    use rayon::prelude::*;
    let row_bytes = 4 * props;
    let start = bytes.len();
    // Sized by zeros written in parallel, so fresh pages are faulted in on every core.
    bytes.par_extend(rayon::iter::repeat_n(0u8, row_bytes * rows.len()));
    bytes[start..]
        .par_chunks_mut(row_bytes.max(1))
        .zip(rows)
        .with_min_len(1024)
        .for_each(|(out, i)| {
            let mut at = 0;
            let mut put = |v: f32| {
                out[at..at + 4].copy_from_slice(&to_bytes(v));
                at += 4;
            };
            for_each_row_value(g, i, &mut put);
            extra.iter().for_each(|(_, v)| put(v[i]));
        });
}

/// Calls `put` with each value of Gaussian `i`'s INRIA row (all properties in file order),
/// without building it: the one definition of the row layout.
fn for_each_row_value(g: &Gaussians<f32>, i: usize, put: &mut impl FnMut(f32)) {
    let k = g.num_coeffs();
    g.means[3 * i..3 * i + 3].iter().for_each(|&v| put(v));
    (0..3).for_each(|_| put(0.0));
    for ch in 0..3 {
        put(g.sh[i * k * 3 + ch]);
    }
    for ch in 0..3 {
        for kk in 1..k {
            put(g.sh[i * k * 3 + kk * 3 + ch]);
        }
    }
    put(g.opacity_logits[i]);
    g.log_scales[3 * i..3 * i + 3].iter().for_each(|&v| put(v));
    g.quats_wxyz[4 * i..4 * i + 4].iter().for_each(|&v| put(v));
}

/// Writes Gaussians as an INRIA PLY file, atomically.
pub fn write_ply(path: &Path, g: &Gaussians<f32>, format: PlyFormat) -> Result<()> {
    write_ply_with(path, g, format, &[])
}

#[cfg(test)]
#[allow(clippy::expect_used)] // tests may panic
mod tests {
    use super::*;

    /// The serial encoding the parallel one replaced: [`row`] after row.
    fn binary_reference(g: &Gaussians<f32>, extra: &[(&str, &[f32])], le: bool) -> Vec<u8> {
        let mut out = Vec::new();
        for i in 0..g.len() {
            let mut r = row(g, i);
            r.extend(extra.iter().map(|(_, v)| v[i]));
            for v in r {
                out.extend_from_slice(&if le { v.to_le_bytes() } else { v.to_be_bytes() });
            }
        }
        out
    }

    /// The file written a chunk at a time holds the bytes of the whole encoding, across a
    /// chunk boundary, for both byte orders and ASCII.
    #[test]
    fn streamed_ply_file_is_the_encoding() {
        let dir = tempfile::tempdir().expect("tempdir");
        let g = crate::bench::scene_of_degree(PLY_CHUNK_ROWS + 77, 11, 2);
        let t: Vec<f32> = (0..g.len()).map(|i| i as f32).collect();
        let extra = [("t", t.as_slice())];
        for format in [
            PlyFormat::BinaryLittleEndian,
            PlyFormat::BinaryBigEndian,
            PlyFormat::Ascii,
        ] {
            let path = dir.path().join("g.ply");
            write_ply_with(&path, &g, format, &extra).expect("write");
            let want = encode_ply_with(&g, format, &extra).expect("encode");
            let got = std::fs::read(&path).expect("read");
            assert!(got == want, "{format:?}: file differs from the encoding");
        }
    }

    #[test]
    fn parallel_binary_rows_are_the_serial_rows() {
        for degree in 0..=4 {
            let g = crate::bench::scene_of_degree(3001, 7 + degree as u64, degree);
            let t: Vec<f32> = (0..g.len()).map(|i| i as f32 * 0.5).collect();
            let extra = [("trbf_center", t.as_slice())];
            for (format, le) in [
                (PlyFormat::BinaryLittleEndian, true),
                (PlyFormat::BinaryBigEndian, false),
            ] {
                let bytes = encode_ply_with(&g, format, &extra).expect("encode");
                let body = binary_reference(&g, &extra, le);
                assert!(
                    bytes.ends_with(&body),
                    "degree {degree} {format:?}: rows differ from the serial encoding"
                );
                let header = bytes.len() - body.len();
                assert!(
                    bytes[..header].ends_with(b"end_header\n"),
                    "degree {degree}: the rows must follow the header"
                );
            }
        }
    }
}
