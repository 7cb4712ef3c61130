//! Trajectory plots: the ground-truth and the aligned estimated camera positions seen from above
//! (projected on the two principal axes of the ground truth, equal scale on both axes), with
//! ticks, a legend and a title, drawn into an RGB8 buffer (no plotting or font dependency: a
//! built-in 5x7 glyph set).

/// An RGB8 canvas, `[H, W, 3]`.
#[derive(Clone, Debug)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// Colours of the plot.
pub const GT_COLOUR: [u8; 3] = [30, 30, 30];
pub const EST_COLOUR: [u8; 3] = [220, 70, 30];

impl Canvas {
    /// A white canvas.
    pub fn new(width: usize, height: usize) -> Self {
        Canvas {
            width,
            height,
            rgb: vec![255; 3 * width * height],
        }
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = 3 * (y as usize * self.width + x as usize);
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A filled square of side `2r + 1` centred at `(x, y)`.
    pub fn dot(&mut self, x: i64, y: i64, r: i64, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    /// A line of brush radius `r` (Bresenham).
    pub fn line(&mut self, a: (i64, i64), b: (i64, i64), r: i64, c: [u8; 3]) {
        let (mut x, mut y) = a;
        let dx = (b.0 - a.0).abs();
        let dy = -(b.1 - a.1).abs();
        let sx = if a.0 < b.0 { 1 } else { -1 };
        let sy = if a.1 < b.1 { 1 } else { -1 };
        let mut err = dx + dy;
        loop {
            self.dot(x, y, r, c);
            if (x, y) == b {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text in the built-in 5x7 font (upper case; unknown characters are blank), `scale` pixels
    /// per glyph pixel, top-left at `(x, y)`. Returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let rows = glyph(ch.to_ascii_uppercase());
            for (ry, bits) in rows.iter().enumerate() {
                for rx in 0..5 {
                    if bits & (0x10 >> rx) != 0 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.put(cx + rx * scale + sx, y + ry as i64 * scale + sy, c);
                            }
                        }
                    }
                }
            }
            cx += 6 * scale;
        }
        cx - x
    }
}

/// Width in pixels of `s` drawn at `scale`.
pub fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        _ => [0; 7],
    }
}

/// A tick step of 1, 2 or 5 times a power of ten giving about `n` ticks over `span`.
pub fn nice_step(span: f64, n: f64) -> f64 {
    if !(span.is_finite() && span > 0.0) {
        return 1.0;
    }
    let raw = span / n;
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    let k = if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    };
    k * p
}

/// The two principal axes (unit, largest variance first) of `points`, or x and y when the points
/// do not span a plane.
pub fn principal_axes(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let n = points.len().max(1) as f64;
    let mut mean = [0.0; 3];
    for p in points {
        for i in 0..3 {
            mean[i] += p[i] / n;
        }
    }
    let mut c = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = nalgebra::Vector3::new(p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]);
        c += d * d.transpose() / n;
    }
    let eig = c.symmetric_eigen();
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let col = |k: usize| {
        let v = eig.eigenvectors.column(idx[k]);
        [v[0], v[1], v[2]]
    };
    if eig.eigenvalues[idx[1]] <= 1e-18 * eig.eigenvalues[idx[0]].max(1e-300) {
        return (mean, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    }
    (mean, col(0), col(1))
}

/// Plots `gt` and `est` (already aligned to `gt`'s frame) on a `width x height` canvas; a big
/// dot marks the first pose of each, axes are in the trajectory's units.
pub fn plot_trajectories(
    gt: &[[f64; 3]],
    est: &[[f64; 3]],
    title: &str,
    width: usize,
    height: usize,
) -> Canvas {
    let mut cv = Canvas::new(width, height);
    let (mean, u, v) = principal_axes(gt);
    let proj = |p: &[f64; 3]| {
        let d = [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]];
        (
            d[0] * u[0] + d[1] * u[1] + d[2] * u[2],
            d[0] * v[0] + d[1] * v[1] + d[2] * v[2],
        )
    };
    let pg: Vec<(f64, f64)> = gt.iter().map(proj).collect();
    let pe: Vec<(f64, f64)> = est
        .iter()
        .map(proj)
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let all = pg.iter().chain(&pe);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // Equal scale on both axes, 8 % margin, at least 1 mm of span.
    let span = ((x1 - x0).max(y1 - y0) * 1.16).max(1e-3);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (ml, mr, mt, mb) = (90i64, 20i64, 50i64, 70i64);
    let pw = width as i64 - ml - mr;
    let ph = height as i64 - mt - mb;
    let side = pw.min(ph).max(10) as f64;
    let sx = span / side;
    let (ax0, ay0) = (cx - 0.5 * pw as f64 * sx, cy - 0.5 * ph as f64 * sx);
    let to_px = |p: (f64, f64)| {
        (
            ml + ((p.0 - ax0) / sx).round() as i64,
            mt + ph - ((p.1 - ay0) / sx).round() as i64,
        )
    };
    let grid = [225, 225, 225];
    let axis = [90, 90, 90];
    let step = nice_step(span, 5.0);
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let mut t = (ax0 / step).ceil() * step;
    while t <= ax0 + pw as f64 * sx {
        let (x, _) = to_px((t, ay0));
        cv.line((x, mt), (x, mt + ph), 0, grid);
        let s = format!("{t:.decimals$}");
        cv.text(x - text_width(&s, 2) / 2, mt + ph + 8, &s, 2, axis);
        t += step;
    }
    let mut t = (ay0 / step).ceil() * step;
    while t <= ay0 + ph as f64 * sx {
        let (_, y) = to_px((ax0, t));
        cv.line((ml, y), (ml + pw, y), 0, grid);
        let s = format!("{t:.decimals$}");
        cv.text(ml - 8 - text_width(&s, 2), y - 7, &s, 2, axis);
        t += step;
    }
    for (a, b) in [
        ((ml, mt), (ml + pw, mt)),
        ((ml, mt + ph), (ml + pw, mt + ph)),
        ((ml, mt), (ml, mt + ph)),
        ((ml + pw, mt), (ml + pw, mt + ph)),
    ] {
        cv.line(a, b, 0, axis);
    }
    for (pts, colour) in [(&pg, GT_COLOUR), (&pe, EST_COLOUR)] {
        for w in pts.windows(2) {
            cv.line(to_px(w[0]), to_px(w[1]), 1, colour);
        }
        for &p in pts.iter() {
            let (x, y) = to_px(p);
            cv.dot(x, y, 2, colour);
        }
        if let Some(&p) = pts.first() {
            let (x, y) = to_px(p);
            cv.dot(x, y, 5, colour);
        }
    }
    cv.text(ml, 14, title, 2, [0, 0, 0]);
    let ly = height as i64 - 26;
    cv.line((ml, ly + 6), (ml + 30, ly + 6), 1, GT_COLOUR);
    let w = cv.text(ml + 38, ly, "GROUND TRUTH", 2, GT_COLOUR);
    let lx = ml + 38 + w + 30;
    cv.line((lx, ly + 6), (lx + 30, ly + 6), 1, EST_COLOUR);
    cv.text(lx + 38, ly, "ESTIMATE (ALIGNED)", 2, EST_COLOUR);
    cv
}

/// One curve of [`plot_curves`]: its name, its points `(x, y)` and its colour.
pub type Series = (String, Vec<(f64, f64)>, [u8; 3]);

/// Line plot of several series `(name, points (x, y), colour)` on a log10 y axis (losses span
/// decades), with ticks at the powers of ten, a legend and a title. Non-positive or non-finite
/// values are skipped; points further apart in x than `max_gap` are not joined.
pub fn plot_curves(
    series: &[Series],
    title: &str,
    x_label: &str,
    max_gap: f64,
    width: usize,
    height: usize,
) -> Canvas {
    let mut cv = Canvas::new(width, height);
    let ok = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite() && p.1 > 0.0;
    let pts = || series.iter().flat_map(|s| s.1.iter().filter(ok));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts() {
        let ly = y.log10();
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(ly);
        y1 = y1.max(ly);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, -1.0, 0.0);
    }
    let (y0, y1) = (y0.floor(), y1.ceil().max(y0.floor() + 1.0));
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let (ml, mr, mt, mb) = (80i64, 170i64, 40i64, 50i64);
    let pw = (width as i64 - ml - mr).max(10);
    let ph = (height as i64 - mt - mb).max(10);
    let tx = |x: f64| ml + ((x - x0) / (x1 - x0) * pw as f64).round() as i64;
    let ty = |ly: f64| mt + ph - ((ly - y0) / (y1 - y0) * ph as f64).round() as i64;
    let axis = [90, 90, 90];
    cv.line((ml, mt), (ml, mt + ph), 0, axis);
    cv.line((ml, mt + ph), (ml + pw, mt + ph), 0, axis);
    let mut e = y0;
    while e <= y1 + 1e-9 {
        let y = ty(e);
        cv.line((ml - 4, y), (ml + pw, y), 0, [225, 225, 225]);
        let label = format!("1E{}", e as i64);
        let lw = text_width(&label, 1);
        cv.text(ml - 8 - lw, y - 3, &label, 1, axis);
        e += 1.0;
    }
    let step = nice_step(x1 - x0, 6.0);
    let mut x = (x0 / step).ceil() * step;
    while x <= x1 + 1e-9 {
        let px = tx(x);
        cv.line((px, mt + ph), (px, mt + ph + 4), 0, axis);
        let label = format!("{}", x as i64);
        cv.text(
            px - text_width(&label, 1) / 2,
            mt + ph + 10,
            &label,
            1,
            axis,
        );
        x += step;
    }
    cv.text(
        ml + pw / 2 - text_width(x_label, 1) / 2,
        mt + ph + 26,
        x_label,
        1,
        axis,
    );
    cv.text(ml, 14, title, 2, [20, 20, 20]);
    for (k, (name, points, colour)) in series.iter().enumerate() {
        // Consecutive points are joined; a gap in x wider than `max_gap` (a term absent from a
        // training stage) leaves the curve open.
        let mut last: Option<((i64, i64), f64)> = None;
        for p in points.iter().filter(ok) {
            let q = (tx(p.0), ty(p.1.log10()));
            match last {
                Some((l, lx)) if p.0 - lx <= max_gap => cv.line(l, q, 0, *colour),
                _ => cv.dot(q.0, q.1, 0, *colour),
            }
            last = Some((q, p.0));
        }
        let ly = mt + 6 + 16 * k as i64;
        cv.line((ml + pw + 14, ly + 3), (ml + pw + 34, ly + 3), 1, *colour);
        cv.text(ml + pw + 40, ly, &name.to_uppercase(), 1, [20, 20, 20]);
    }
    cv
}
