//! The raster packer: each chart's texel footprint (the texels its triangles may touch, row by
//! row, in its four quarter-turn rotations) is placed bottom-left first against an occupancy
//! bitmap of the charts placed so far, dilated by the gutter, so that small charts also fill
//! holes that other charts enclose (the windows of a frame's faces). The texel density is the
//! largest for which every chart fits ([`search_scale`]).

use super::projection::Chart;
use anyhow::Result;
use glam::DVec2;

/// Where the packer put a chart: its box's bottom-left texel and its rotation (quarter turns
/// counter-clockwise, see [`chart_texels`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct Placement {
    pub(super) x: usize,
    pub(super) y: usize,
    pub(super) rot: u8,
}

/// Packs `charts` into a `size`² texture with `gutter` texels between charts and around the
/// border, at the largest texel density (texels per world unit) that fits, within 0.1% (10
/// bisections); returns that density and every chart's placement. Fails if the charts fit at
/// no density.
pub(super) fn pack(charts: &[Chart], size: usize, gutter: usize) -> Result<(f64, Vec<Placement>)> {
    // The search starts where the charts would cover the whole texture: no packing succeeds
    // above.
    let total_area: f64 = charts.iter().map(Chart::area).sum();
    let start = size as f64 / total_area.sqrt().max(1e-300);
    search_scale(start, 10, |s| raster_pack(charts, s, size, gutter)).ok_or_else(|| {
        anyhow::anyhow!(
            "{} charts do not fit a {size}² texture with a gutter of {gutter} texels",
            charts.len()
        )
    })
}

/// Texel coordinates of a chart's vertices at `scale`, in the rotation `rot` (quarter turns
/// counter-clockwise) of its `w`×`h` texel box, and that box's size in the rotation.
pub(super) fn chart_texels(chart: &Chart, scale: f64, rot: u8) -> (Vec<DVec2>, usize, usize) {
    let w = (chart.size.x * scale).ceil() + 1.0;
    let h = (chart.size.y * scale).ceil() + 1.0;
    let q: Vec<DVec2> = chart
        .coords
        .iter()
        .map(|p| {
            let t = *p * scale + DVec2::splat(0.5);
            match rot {
                0 => t,
                1 => DVec2::new(h - t.y, t.x),
                2 => DVec2::new(w - t.x, h - t.y),
                _ => DVec2::new(t.y, w - t.x),
            }
        })
        .collect();
    let (w, h) = (w as usize, h as usize);
    if rot.is_multiple_of(2) {
        (q, w, h)
    } else {
        (q, h, w)
    }
}

/// The order charts are placed in: longest side first, then largest rectangle, then index
/// (deterministic).
fn packing_order(charts: &[Chart], scale: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..charts.len()).collect();
    let key = |c: &Chart| {
        let (w, h) = (c.size.x * scale, c.size.y * scale);
        (w.max(h), w * h)
    };
    order.sort_by(|&a, &b| {
        let (ka, kb) = (key(&charts[a]), key(&charts[b]));
        kb.0.total_cmp(&ka.0)
            .then(kb.1.total_cmp(&ka.1))
            .then(a.cmp(&b))
    });
    order
}

/// A chart's footprint: per texel row of its box, sorted disjoint column intervals `[a, b)`.
type Footprint = Vec<Vec<(i32, i32)>>;

/// The texels a chart's triangles may touch at one scale in its four rotations (see
/// [`chart_texels`]), row by row: for each texel row of the rotated box, sorted disjoint column
/// intervals `[a, b)`. A texel is in when the triangle meets the closed texel row and its
/// column lies within the triangle's extent across that row (a superset of the texels whose
/// interior meets it). The chart is rasterized once, unrotated, into a bitmap; the quarter
/// turns map texel cells onto texel cells, so the other rotations are read off the bitmap.
fn chart_rows(chart: &Chart, scale: f64) -> [Footprint; 4] {
    let (q, w, h) = chart_texels(chart, scale, 0);
    let words = w.div_ceil(64);
    let mut bits = vec![0u64; words * h];
    for tri in &chart.local_tris {
        let p = tri.map(|v| q[v as usize]);
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        let y0 = (lo.y.floor().max(0.0) as usize).min(h - 1);
        let y1 = ((hi.y.ceil() - 1.0).max(lo.y.floor()).max(0.0) as usize).min(h - 1);
        for y in y0..=y1 {
            let (s0, s1) = (y as f64, y as f64 + 1.0);
            let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..3 {
                let (a, b) = (p[k], p[(k + 1) % 3]);
                if a.y >= s0 && a.y <= s1 {
                    x0 = x0.min(a.x);
                    x1 = x1.max(a.x);
                }
                for s in [s0, s1] {
                    if (a.y - s) * (b.y - s) < 0.0 {
                        let x = a.x + (s - a.y) / (b.y - a.y) * (b.x - a.x);
                        x0 = x0.min(x);
                        x1 = x1.max(x);
                    }
                }
            }
            if x0 > x1 {
                // Rounding left the row without a point: take the triangle's extent.
                (x0, x1) = (lo.x, hi.x);
            }
            let c0 = (x0.floor().max(0.0) as usize).min(w - 1);
            let c1 = (x1.ceil() as usize).clamp(c0 + 1, w);
            let row = &mut bits[y * words..(y + 1) * words];
            for c in c0..c1 {
                row[c / 64] |= 1 << (c % 64);
            }
        }
    }
    let bit = |c: usize, r: usize| bits[r * words + c / 64] >> (c % 64) & 1 == 1;
    // Runs of set bits along a line of `n` cells.
    let runs = |n: usize, get: &dyn Fn(usize) -> bool| -> Vec<(i32, i32)> {
        let mut out = Vec::new();
        let mut k = 0;
        while k < n {
            if get(k) {
                let start = k;
                while k < n && get(k) {
                    k += 1;
                }
                out.push((start as i32, k as i32));
            } else {
                k += 1;
            }
        }
        out
    };
    let rot0: Footprint = (0..h).map(|r| runs(w, &|c| bit(c, r))).collect();
    // Half turn: cell (c, r) → (w − 1 − c, h − 1 − r).
    let rot2 = (0..h)
        .map(|r| {
            rot0[h - 1 - r]
                .iter()
                .rev()
                .map(|&(a, b)| (w as i32 - b, w as i32 - a))
                .collect()
        })
        .collect();
    // Quarter turn: cell (c, r) → (h − 1 − r, c): row c of the turned box is column c,
    // reversed.
    let rot1 = (0..w).map(|c| runs(h, &|k| bit(c, h - 1 - k))).collect();
    // Three quarters: cell (c, r) → (r, w − 1 − c).
    let rot3 = (0..w).map(|k| runs(h, &|r| bit(w - 1 - k, r))).collect();
    [rot0, rot1, rot2, rot3]
}

/// Sorts intervals `[a, b)` and merges those that overlap or touch.
fn merge_intervals(row: &mut Vec<(i32, i32)>) {
    row.sort_unstable();
    let mut out: Vec<(i32, i32)> = Vec::with_capacity(row.len());
    for &(a, b) in row.iter() {
        match out.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    *row = out;
}

/// An occupancy bitmap of `size`² texels, one bit per texel, rows of `words` 64-bit words.
struct Occupancy {
    bits: Vec<u64>,
    words: usize,
    size: usize,
    /// The longest run of free texels in each row.
    max_run: Vec<i32>,
}

impl Occupancy {
    fn new(size: usize) -> Self {
        let words = size.div_ceil(64);
        Self {
            bits: vec![0; words * size],
            words,
            size,
            max_run: vec![size as i32; size],
        }
    }

    /// Recomputes `max_run[y]`.
    fn update_run(&mut self, y: usize) {
        let (mut x, mut best) = (0, 0);
        while x < self.size {
            let f = self.first_clear(y, x);
            if f >= self.size {
                break;
            }
            let e = self.first_set(y, f, self.size).unwrap_or(self.size);
            best = best.max(e - f);
            x = e;
        }
        self.max_run[y] = best as i32;
    }

    /// The first occupied texel of row `y` in columns `[from, to)`.
    fn first_set(&self, y: usize, from: usize, to: usize) -> Option<usize> {
        let row = &self.bits[y * self.words..(y + 1) * self.words];
        let mut i = from;
        while i < to {
            let word = row[i / 64] >> (i % 64);
            if word != 0 {
                let p = i + word.trailing_zeros() as usize;
                return (p < to).then_some(p);
            }
            i = (i / 64 + 1) * 64;
        }
        None
    }

    /// The first free texel of row `y` at or after column `from` (`size` if none).
    fn first_clear(&self, y: usize, from: usize) -> usize {
        let row = &self.bits[y * self.words..(y + 1) * self.words];
        let mut i = from;
        while i < self.size {
            let word = !row[i / 64] >> (i % 64);
            if word != 0 {
                return (i + word.trailing_zeros() as usize).min(self.size);
            }
            i = (i / 64 + 1) * 64;
        }
        self.size
    }

    /// Marks columns `[from, to)` of row `y` occupied.
    fn set(&mut self, y: usize, from: usize, to: usize) {
        let row = &mut self.bits[y * self.words..(y + 1) * self.words];
        for i in from..to {
            row[i / 64] |= 1 << (i % 64);
        }
    }

    /// Marks the texels of footprint `rows` with its box's bottom-left texel at `(x, y)`
    /// occupied.
    fn place(&mut self, rows: &Footprint, x: i32, y: i32) {
        for (r, row) in rows.iter().enumerate() {
            let ay = (y + r as i32) as usize;
            for &(a, b) in row {
                self.set(ay, (x + a) as usize, (x + b) as usize);
            }
            self.update_run(ay);
        }
    }
}

/// The intervals a footprint's position is tested with: the footprint dilated by `gutter`
/// texels along rows, columns and diagonals, as `(row offset from the box's bottom, a, b)`
/// with columns `[a, b)` relative to the box's left, widest first.
fn dilated_tests(rows: &Footprint, gutter: usize) -> Vec<(i32, i32, i32)> {
    let g = gutter as i32;
    let mut dil: Vec<Vec<(i32, i32)>> = vec![Vec::new(); rows.len() + 2 * gutter];
    for (r, row) in rows.iter().enumerate() {
        for &(a, b) in row {
            for d in &mut dil[r..=r + 2 * gutter] {
                d.push((a - g, b + g));
            }
        }
    }
    let mut tests: Vec<(i32, i32, i32)> = Vec::new();
    for (j, d) in dil.iter_mut().enumerate() {
        merge_intervals(d);
        tests.extend(d.iter().map(|&(a, b)| (j as i32 - g, a, b)));
    }
    tests.sort_by_key(|&(r, a, b)| (std::cmp::Reverse(b - a), r, a));
    tests
}

/// The lowest free position of one rotation of a chart, as `(top, y, x)`: the footprint
/// `rows` (non-empty rows `r_lo..=r_hi`) at box bottom-left `(x, y)` with its dilation
/// `tests` ([`dilated_tests`]) meeting no occupied texel and staying inside the texture; the
/// lowest top, then the lowest `y`, then the leftmost `x`. Only positions better than `bound`
/// (`(top, y)` of the best position of another rotation) are looked for; `None` if there is
/// none. Every row of positions is scanned left to right, jumping past each occupied run that
/// blocks a footprint row; `tests` is reordered so the interval that failed last goes first.
fn lowest_position(
    occ: &Occupancy,
    tests: &mut [(i32, i32, i32)],
    r_lo: i32,
    r_hi: i32,
    gutter: usize,
    bound: Option<(i32, i32)>,
) -> Option<(i32, i32, i32)> {
    let g = gutter as i32;
    let n = occ.size as i32;
    // Quick rejection of a row of positions: some footprint rows of the widest intervals,
    // each against the longest free run of its atlas row.
    let quick: Vec<(i32, i32)> = tests.iter().take(4).map(|&(r, a, b)| (r, b - a)).collect();
    let a_min = tests.iter().map(|t| t.1).min()?;
    let b_max = tests.iter().map(|t| t.2).max()?;
    let (x_lo, x_hi) = ((-a_min).max(0), n - b_max);
    let (y_lo, y_hi) = ((g - r_lo).max(0), n - 1 - g - r_hi);
    let top_off = r_hi + 1;
    for y in y_lo..=y_hi {
        let top = y + top_off;
        if bound.is_some_and(|b| (top, y) >= b) {
            break;
        }
        if quick
            .iter()
            .any(|&(r, w)| occ.max_run[(y + r) as usize] < w)
        {
            continue;
        }
        let mut x = x_lo;
        'cols: while x <= x_hi {
            for i in 0..tests.len() {
                let (r, a, b) = tests[i];
                let row = (y + r) as usize;
                if let Some(o) = occ.first_set(row, (x + a) as usize, (x + b) as usize) {
                    // Every position until this interval starts past the run is blocked.
                    x = occ.first_clear(row, o) as i32 - a;
                    // The interval that failed is tested first at the next positions.
                    tests[..=i].rotate_right(1);
                    continue 'cols;
                }
            }
            return Some((top, y, x));
        }
    }
    None
}

/// Packs chart footprints ([`chart_rows`]) into a `size`² texture, largest first, each at the
/// position and quarter-turn rotation where its top ends lowest (then lowest, then leftmost)
/// among all positions where its footprint dilated by `gutter` texels (along rows, columns and
/// diagonals) meets no texel of a chart placed before and stays inside the texture: bottom-left
/// fill against an occupancy bitmap, so a chart may go into a hole enclosed by others (see
/// [`lowest_position`]). `None` if the charts do not all fit. Deterministic.
fn raster_pack(charts: &[Chart], scale: f64, size: usize, gutter: usize) -> Option<Vec<Placement>> {
    let order = packing_order(charts, scale);
    let mut occ = Occupancy::new(size);
    let mut out = vec![Placement { x: 0, y: 0, rot: 0 }; charts.len()];
    for &ci in &order {
        // (top, y, x, rot, footprint) of the best position so far.
        let mut best: Option<(i32, i32, i32, u8, Footprint)> = None;
        let footprints = chart_rows(&charts[ci], scale);
        // The unrotated box is footprints[1].len() columns by footprints[0].len() rows.
        let (w0, h0) = (footprints[1].len(), footprints[0].len());
        for (rot, rows) in (0..4u8).zip(footprints) {
            let (w, h) = if rot % 2 == 0 { (w0, h0) } else { (h0, w0) };
            if w + 2 * gutter > size || h + 2 * gutter > size {
                continue;
            }
            let Some(r_lo) = rows.iter().position(|r| !r.is_empty()) else {
                continue;
            };
            let r_hi = rows.iter().rposition(|r| !r.is_empty()).unwrap_or(r_lo) as i32;
            let mut tests = dilated_tests(&rows, gutter);
            let bound = best.as_ref().map(|b| (b.0, b.1));
            if let Some((top, y, x)) =
                lowest_position(&occ, &mut tests, r_lo as i32, r_hi, gutter, bound)
            {
                best = Some((top, y, x, rot, rows));
            }
        }
        let (_, y, x, rot, rows) = best?;
        occ.place(&rows, x, y);
        out[ci] = Placement {
            x: x as usize,
            y: y as usize,
            rot,
        };
    }
    Some(out)
}

/// A large scale (texels per world unit) at which `pack` succeeds, and its result: from
/// `start`, halved until a packing succeeds (at most 60 times), then `steps` bisections between
/// that scale and the last one that failed, then probes 1% to 5% above the result (packing is
/// not monotonic in the scale), keeping the largest that succeeds.
fn search_scale<P>(
    start: f64,
    steps: usize,
    mut pack: impl FnMut(f64) -> Option<P>,
) -> Option<(f64, P)> {
    let mut hi = start;
    let mut probe = start;
    let mut found = None;
    for _ in 0..60 {
        if let Some(p) = pack(probe) {
            found = Some((probe, p));
            break;
        }
        hi = probe;
        probe *= 0.5;
    }
    let (mut lo, mut placed) = found?;
    for _ in 0..steps {
        let mid = 0.5 * (lo + hi);
        match pack(mid) {
            Some(p) => {
                lo = mid;
                placed = p;
            }
            None => hi = mid,
        }
    }
    // Packings are not monotonic in the scale (a chart that grows a little may nest better):
    // a few probes above the bisection's result.
    let base = lo;
    for k in 1..=5 {
        let s = base * (1.0 + 0.01 * k as f64);
        if let Some(p) = pack(s) {
            lo = s;
            placed = p;
        }
    }
    Some((lo, placed))
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn footprints_of_the_four_rotations_are_the_rotated_rasters() {
        // An L-shaped chart of three unit squares (six triangles), at 3.3 texels per unit.
        let coords: Vec<DVec2> = [(0., 0.), (1., 0.), (2., 0.), (0., 1.), (1., 1.), (2., 1.)]
            .iter()
            .chain(&[(0., 2.), (1., 2.)])
            .map(|&(x, y)| DVec2::new(x, y))
            .collect();
        let chart = Chart {
            axis: DVec3::Z,
            vertices: (0..8).collect(),
            coords,
            size: DVec2::new(2.0, 2.0),
            local_tris: vec![
                [0, 1, 4],
                [0, 4, 3],
                [1, 2, 5],
                [1, 5, 4],
                [3, 4, 7],
                [3, 7, 6],
            ],
        };
        let rows = chart_rows(&chart, 3.3);
        for (rot, rows) in rows.iter().enumerate() {
            // Every texel whose centre lies in a triangle of the turned chart is in its
            // footprint, and the footprint has at most a texel's border more.
            let (q, w, h) = chart_texels(&chart, 3.3, rot as u8);
            assert_eq!(rows.len(), h, "rotation {rot}");
            let has = |c: i32, r: usize| rows[r].iter().any(|&(a, b)| a <= c && c < b);
            let mut centres = 0;
            for r in 0..h {
                for c in 0..w {
                    let p = DVec2::new(c as f64 + 0.5, r as f64 + 0.5);
                    let inside = chart.local_tris.iter().any(|t| {
                        let [a, b, d] = t.map(|v| q[v as usize]);
                        [(a, b), (b, d), (d, a)]
                            .iter()
                            .all(|&(u, v)| (v - u).perp_dot(p - u) >= 0.0)
                    });
                    if inside {
                        centres += 1;
                        assert!(has(c as i32, r), "rotation {rot}: texel ({c}, {r}) missing");
                    }
                }
            }
            let filled: usize = rows.iter().flatten().map(|&(a, b)| (b - a) as usize).sum();
            assert!(
                centres >= 30 && filled <= centres + 2 * (w + h),
                "rotation {rot}"
            );
            assert!(filled < w * h, "rotation {rot}: the empty quarter is empty");
        }
        // The empty quarter is at the top right unrotated, top left after a quarter turn.
        let top = |r: &Vec<Vec<(i32, i32)>>| r.last().unwrap().clone();
        assert!(top(&rows[0])[0].0 == 0 && top(&rows[0])[0].1 < 7);
        assert!(top(&rows[1])[0].0 > 0 && top(&rows[1])[0].1 == 8);
    }
}
