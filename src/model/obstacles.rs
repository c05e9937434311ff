//! Obstacles and the obstacle activity of discretizing neurons (Sec. 3.1).
//!
//! A neuron's *obstacle activity* is the fraction of its cell (the box of one spacing around its
//! centre) that obstacles cover. Neurons whose obstacle activity exceeds a threshold are inactive;
//! the default threshold 0 is the paper's "prudence": any neuron whose cell touches an obstacle is
//! inactive, so the cells of active neurons are wholly free.
//!
//! Maps: Moving AI `.map` files (axis 0 = column x, axis 1 = row y exactly as in the file, so a
//! scenario's `(x, y)` is lattice cell `(x, y)`), ROS map_server PGM + YAML (row 0 of the image is
//! the top, i.e. the largest y, as map_server defines it), and n-D occupancy arrays (axis 0 fastest).

use super::error::{check_vector, ModelError};
use super::grid::Discretization;
use std::path::Path;

/// An n-D occupancy array over the whole box: one flag per cell, axis 0 varying fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    shape: Vec<usize>,
    occupied: Vec<bool>,
}

impl OccupancyGrid {
    /// A grid of `shape` cells with `occupied[i]` nonzero for obstacle cells.
    pub fn new(shape: Vec<usize>, occupied: Vec<bool>) -> Result<Self, ModelError> {
        let bad = |why: String| ModelError::Map {
            source_name: "occupancy".into(),
            why,
        };
        if shape.is_empty() || shape.contains(&0) {
            return Err(bad(format!("shape {shape:?} has an empty axis")));
        }
        let len = shape
            .iter()
            .try_fold(1usize, |a, &k| a.checked_mul(k))
            .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
        if len != occupied.len() {
            return Err(bad(format!(
                "shape {shape:?} needs {len} cells, {} given",
                occupied.len()
            )));
        }
        Ok(OccupancyGrid { shape, occupied })
    }

    /// From bytes, nonzero = obstacle (the gRPC `OccupancyGrid` layout).
    pub fn from_bytes(shape: Vec<usize>, bytes: &[u8]) -> Result<Self, ModelError> {
        OccupancyGrid::new(shape, bytes.iter().map(|b| *b != 0).collect())
    }

    /// Cells per axis.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Occupancy flags, axis 0 fastest.
    pub fn occupied(&self) -> &[bool] {
        &self.occupied
    }

    /// Number of occupied cells.
    pub fn count_occupied(&self) -> usize {
        self.occupied.iter().filter(|o| **o).count()
    }

    fn flag(&self, coords: &[usize]) -> bool {
        let mut i = 0;
        let mut stride = 1;
        for (c, k) in coords.iter().zip(&self.shape) {
            i += c * stride;
            stride *= k;
        }
        self.occupied[i]
    }

    /// Parses a Moving AI `.map` file's text (`type`, `height`, `width`, `map`, then the rows).
    /// `.`, `G` and `S` are free; `@`, `O`, `T` and `W` are obstacles.
    pub fn parse_movingai(name: &str, text: &str) -> Result<Self, ModelError> {
        let bad = |line: usize, why: String| ModelError::Map {
            source_name: name.to_string(),
            why: format!("line {line}: {why}"),
        };
        let mut lines = text.lines().enumerate();
        let (mut height, mut width) = (None, None);
        loop {
            let (no, line) = lines
                .next()
                .ok_or_else(|| bad(0, "missing `map` line".into()))?;
            let mut words = line.split_whitespace();
            match (words.next(), words.next()) {
                (Some("type"), _) => {}
                (Some("height"), Some(v)) => {
                    height = Some(v.parse::<usize>().map_err(|e| bad(no + 1, e.to_string()))?)
                }
                (Some("width"), Some(v)) => {
                    width = Some(v.parse::<usize>().map_err(|e| bad(no + 1, e.to_string()))?)
                }
                (Some("map"), None) => break,
                (None, _) => {}
                _ => return Err(bad(no + 1, format!("unexpected header line {line:?}"))),
            }
        }
        let height = height.ok_or_else(|| bad(0, "missing height".into()))?;
        let width = width.ok_or_else(|| bad(0, "missing width".into()))?;
        if height == 0 || width == 0 || height.saturating_mul(width) > 1 << 28 {
            return Err(bad(0, format!("size {width}x{height} is out of range")));
        }
        let mut occupied = vec![false; width * height];
        let mut rows = 0;
        for (no, line) in lines {
            let line = line.trim_end_matches('\r');
            if line.is_empty() && rows == height {
                continue;
            }
            if rows == height {
                return Err(bad(no + 1, format!("more than {height} rows")));
            }
            if line.len() != width {
                return Err(bad(
                    no + 1,
                    format!("row has {} characters, width is {width}", line.len()),
                ));
            }
            for (x, ch) in line.bytes().enumerate() {
                occupied[rows * width + x] = match ch {
                    b'.' | b'G' | b'S' => false,
                    b'@' | b'O' | b'T' | b'W' => true,
                    other => {
                        return Err(bad(
                            no + 1,
                            format!("unknown terrain {:?} at column {x}", other as char),
                        ))
                    }
                };
            }
            rows += 1;
        }
        if rows != height {
            return Err(bad(0, format!("{rows} rows, height is {height}")));
        }
        OccupancyGrid::new(vec![width, height], occupied)
    }

    /// Reads a Moving AI `.map` file.
    pub fn read_movingai(path: &Path) -> Result<Self, ModelError> {
        let text = read_text(path)?;
        OccupancyGrid::parse_movingai(&path.display().to_string(), &text)
    }

    /// Reads a ROS map_server map: the YAML file and the PGM image it names. Returns the grid and
    /// the box it covers (`origin` to `origin + size * resolution`; the yaw must be 0).
    pub fn read_ros(yaml_path: &Path) -> Result<RosMap, ModelError> {
        let text = read_text(yaml_path)?;
        let name = yaml_path.display().to_string();
        let meta = RosMeta::parse(&name, &text)?;
        let image_path = yaml_path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join(&meta.image);
        let bytes = std::fs::read(&image_path).map_err(|e| ModelError::Io {
            path: image_path.display().to_string(),
            why: e.to_string(),
        })?;
        let pgm = Pgm::parse(&image_path.display().to_string(), &bytes)?;
        RosMap::from_parts(&name, &meta, &pgm)
    }
}

/// A ROS map_server map: its occupancy grid and the box it covers.
#[derive(Debug, Clone, PartialEq)]
pub struct RosMap {
    /// Occupancy, axis 0 = x (image column), axis 1 = y (image row from the bottom).
    pub grid: OccupancyGrid,
    /// Lower corner (the map's origin).
    pub lower: Vec<f64>,
    /// Upper corner.
    pub upper: Vec<f64>,
}

#[derive(Debug)]
struct RosMeta {
    image: String,
    resolution: f64,
    origin: [f64; 3],
    negate: bool,
    free_thresh: f64,
    raw: bool,
}

impl RosMeta {
    fn parse(name: &str, text: &str) -> Result<Self, ModelError> {
        let bad = |why: String| ModelError::Map {
            source_name: name.to_string(),
            why,
        };
        let (mut image, mut resolution, mut origin) = (None, None, None);
        let (mut negate, mut free_thresh, mut raw_mode) = (false, 0.196, false);
        for (no, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (key, value) = line
                .split_once(':')
                .ok_or_else(|| bad(format!("line {}: expected `key: value`", no + 1)))?;
            let value = value.trim();
            let num = |v: &str| {
                v.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| bad(format!("line {}: {key} is not a number", no + 1)))
            };
            match key.trim() {
                "image" => image = Some(value.trim_matches(|c| c == '"' || c == '\'').to_string()),
                "resolution" => resolution = Some(num(value)?),
                "origin" => {
                    let inner = value.trim_start_matches('[').trim_end_matches(']');
                    let v: Vec<f64> = inner.split(',').map(num).collect::<Result<_, _>>()?;
                    if v.len() != 3 {
                        return Err(bad(format!("line {}: origin needs [x, y, yaw]", no + 1)));
                    }
                    origin = Some([v[0], v[1], v[2]]);
                }
                "negate" => {
                    negate = match value.trim_matches(|c| c == '"' || c == '\'') {
                        "true" | "True" => true,
                        "false" | "False" => false,
                        v => num(v)? != 0.0,
                    }
                }
                "free_thresh" => free_thresh = num(value)?,
                "mode" => raw_mode = value.trim_matches(|c| c == '"' || c == '\'') == "raw",
                // occupied_thresh only splits occupied from unknown, and both are blocked here
                _ => {}
            }
        }
        let resolution = resolution.ok_or_else(|| bad("missing resolution".into()))?;
        if resolution <= 0.0 {
            return Err(bad(format!("resolution {resolution} is not positive")));
        }
        let origin = origin.ok_or_else(|| bad("missing origin".into()))?;
        if origin[2] != 0.0 {
            return Err(bad(
                "rotated maps (origin yaw != 0) are not supported".into()
            ));
        }
        if !(0.0..=1.0).contains(&free_thresh) {
            return Err(bad(format!("free_thresh {free_thresh} is not in [0, 1]")));
        }
        Ok(RosMeta {
            image: image.ok_or_else(|| bad("missing image".into()))?,
            resolution,
            origin,
            negate,
            free_thresh,
            raw: raw_mode,
        })
    }
}

/// A greyscale PGM image (P2 or P5, 8 or 16 bit).
struct Pgm {
    width: usize,
    height: usize,
    maxval: u32,
    pixels: Vec<u32>,
}

impl Pgm {
    fn parse(name: &str, bytes: &[u8]) -> Result<Self, ModelError> {
        let bad = |why: &str| ModelError::Map {
            source_name: name.to_string(),
            why: why.to_string(),
        };
        let mut pos = 0;
        let mut token = || -> Option<String> {
            loop {
                while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                    pos += 1;
                }
                if pos < bytes.len() && bytes[pos] == b'#' {
                    while pos < bytes.len() && bytes[pos] != b'\n' {
                        pos += 1;
                    }
                    continue;
                }
                break;
            }
            let start = pos;
            while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            (pos > start).then(|| String::from_utf8_lossy(&bytes[start..pos]).into_owned())
        };
        let magic = token().ok_or_else(|| bad("empty image"))?;
        let mut dim = || -> Result<usize, ModelError> {
            token()
                .and_then(|t| t.parse().ok())
                .ok_or_else(|| bad("bad PGM header"))
        };
        let width = dim()?;
        let height = dim()?;
        let maxval = dim()? as u32;
        if width == 0 || height == 0 || width.saturating_mul(height) > 1 << 28 {
            return Err(bad("PGM size out of range"));
        }
        if maxval == 0 || maxval > 65535 {
            return Err(bad("PGM maxval out of range"));
        }
        let n = width * height;
        let pixels = match magic.as_str() {
            "P5" => {
                let start = pos + 1; // one whitespace byte after maxval
                let wide = maxval > 255;
                let need = n * if wide { 2 } else { 1 };
                let data = bytes
                    .get(start..start + need)
                    .ok_or_else(|| bad("PGM pixel data is truncated"))?;
                if wide {
                    data.chunks(2)
                        .map(|c| u32::from(c[0]) << 8 | u32::from(c[1]))
                        .collect()
                } else {
                    data.iter().map(|b| u32::from(*b)).collect()
                }
            }
            "P2" => {
                let mut v = Vec::with_capacity(n);
                for _ in 0..n {
                    v.push(dim()? as u32);
                }
                v
            }
            _ => return Err(bad("not a PGM image (P2 or P5)")),
        };
        Ok(Pgm {
            width,
            height,
            maxval,
            pixels,
        })
    }
}

impl RosMap {
    fn from_parts(name: &str, meta: &RosMeta, pgm: &Pgm) -> Result<Self, ModelError> {
        let (w, h) = (pgm.width, pgm.height);
        let mut occupied = vec![false; w * h];
        for row in 0..h {
            for x in 0..w {
                let pixel = pgm.pixels[row * w + x];
                // map_server: a cell is free when its occupancy probability is below
                // free_thresh, occupied above occupied_thresh and unknown between; unknown
                // cells are blocked here. p = (255 − value)/255, or value/255 when negated;
                // in raw mode the value is the occupancy in per cent (255 = unknown).
                let free = if meta.raw {
                    f64::from(pixel) < 100.0 * meta.free_thresh
                } else {
                    let v = f64::from(pixel) / f64::from(pgm.maxval);
                    let p = if meta.negate { v } else { 1.0 - v };
                    p < meta.free_thresh
                };
                occupied[(h - 1 - row) * w + x] = !free;
            }
        }
        let grid = OccupancyGrid::new(vec![w, h], occupied).map_err(|e| ModelError::Map {
            source_name: name.to_string(),
            why: e.to_string(),
        })?;
        let lower = vec![meta.origin[0], meta.origin[1]];
        let upper = vec![
            meta.origin[0] + w as f64 * meta.resolution,
            meta.origin[1] + h as f64 * meta.resolution,
        ];
        Ok(RosMap { grid, lower, upper })
    }
}

fn read_text(path: &Path) -> Result<String, ModelError> {
    std::fs::read_to_string(path).map_err(|e| ModelError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    })
}

/// One obstacle in state space.
#[derive(Debug, Clone, PartialEq)]
pub enum Obstacle {
    /// An axis-aligned box `lower..upper`.
    Box {
        /// Lower corner.
        lower: Vec<f64>,
        /// Upper corner.
        upper: Vec<f64>,
    },
    /// A ball.
    Ball {
        /// Centre.
        center: Vec<f64>,
        /// Radius.
        radius: f64,
    },
    /// An occupancy grid covering the whole box of the discretization.
    Grid(OccupancyGrid),
}

impl Obstacle {
    /// Checks the obstacle's numbers against dimension `n`.
    pub fn validate(&self, n: usize) -> Result<(), ModelError> {
        match self {
            Obstacle::Box { lower, upper } => {
                check_vector("obstacle box lower", lower, n)?;
                check_vector("obstacle box upper", upper, n)?;
                if lower.iter().zip(upper).any(|(l, u)| u < l) {
                    return Err(ModelError::invalid(
                        "obstacle box",
                        format!("upper {upper:?} is below lower {lower:?}"),
                    ));
                }
            }
            Obstacle::Ball { center, radius } => {
                check_vector("obstacle ball center", center, n)?;
                if !radius.is_finite() || *radius < 0.0 {
                    return Err(ModelError::invalid(
                        "obstacle ball radius",
                        format!("{radius} is not a non-negative number"),
                    ));
                }
            }
            Obstacle::Grid(g) => {
                if g.shape.len() != n {
                    return Err(ModelError::Dimension {
                        what: "occupancy shape".into(),
                        expected: n,
                        got: g.shape.len(),
                    });
                }
            }
        }
        Ok(())
    }
}

/// The obstacles of a world, over the box `lower..upper`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Obstacles {
    lower: Vec<f64>,
    upper: Vec<f64>,
    items: Vec<Obstacle>,
}

impl Obstacles {
    /// Validated obstacles over the box.
    pub fn new(lower: &[f64], upper: &[f64], items: Vec<Obstacle>) -> Result<Self, ModelError> {
        let n = lower.len();
        check_vector("upper", upper, n)?;
        for o in &items {
            o.validate(n)?;
        }
        Ok(Obstacles {
            lower: lower.to_vec(),
            upper: upper.to_vec(),
            items,
        })
    }

    /// No obstacles.
    pub fn none(disc: &dyn Discretization) -> Self {
        Obstacles {
            lower: disc.lower().to_vec(),
            upper: disc.upper().to_vec(),
            items: vec![],
        }
    }

    /// The obstacles.
    pub fn items(&self) -> &[Obstacle] {
        &self.items
    }

    /// True when `q` lies inside an obstacle (the exact geometry, used for collision checks).
    pub fn contains(&self, q: &[f64]) -> bool {
        self.items.iter().any(|o| match o {
            Obstacle::Box { lower, upper } => q
                .iter()
                .zip(lower.iter().zip(upper))
                .all(|(x, (l, u))| *x > *l && *x < *u),
            Obstacle::Ball { center, radius } => {
                q.iter()
                    .zip(center)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    < radius * radius
            }
            Obstacle::Grid(g) => {
                let mut c = [0usize; 16];
                for a in 0..q.len() {
                    let t = (q[a] - self.lower[a]) / (self.upper[a] - self.lower[a])
                        * g.shape[a] as f64;
                    c[a] = (t.floor().max(0.0) as usize).min(g.shape[a] - 1);
                }
                g.flag(&c[..q.len()])
            }
        })
    }

    /// Obstacle activity of each neuron: the largest fraction of its window covered by one obstacle
    /// (for a grid: by its occupied cells together). The window is the neuron's cell widened by
    /// `margin` spacings on every side: with a margin, neurons near an obstacle fall silent too,
    /// which keeps the plant that far from it (the paper's "prudence").
    pub fn activity(&self, disc: &dyn Discretization, margin: f64) -> Vec<f64> {
        let widen: Vec<f64> = disc.spacing().iter().map(|h| h * margin.max(0.0)).collect();
        self.activity_widened(disc, &widen)
    }

    /// Obstacle activity of each neuron over its cell widened by `widen[a]` (state units) on both
    /// sides along axis a.
    pub fn activity_widened(&self, disc: &dyn Discretization, widen: &[f64]) -> Vec<f64> {
        let n = disc.dim();
        let h: Vec<f64> = disc
            .spacing()
            .iter()
            .zip(widen)
            .map(|(x, w)| x + 2.0 * w.max(0.0))
            .collect();
        let h = h.as_slice();
        let mut c = vec![0.0; n];
        (0..disc.len())
            .map(|i| {
                disc.centre(i, &mut c);
                self.items
                    .iter()
                    .map(|o| self.coverage(o, &c, h))
                    .fold(0.0, f64::max)
            })
            .collect()
    }

    /// The active (free-space) mask: obstacle activity (with `margin`) not above `threshold`.
    pub fn active_mask(&self, disc: &dyn Discretization, threshold: f64, margin: f64) -> Vec<bool> {
        self.activity(disc, margin)
            .iter()
            .map(|a| *a <= threshold)
            .collect()
    }

    /// The active mask with a clearance (`widen[a]` state units along axis a) that never changes
    /// the connectivity of free space.
    ///
    /// A neuron is *blocked* when its own cell's obstacle activity is above `threshold`; blocked
    /// neurons are always silent. A free neuron whose cell widened by `clearance` on every side
    /// is above the threshold lies in the *clearance band*; band neurons fall silent one at a
    /// time, nearest the obstacles first, but only while the silencing keeps free space as
    /// connected as it was: a band neuron stays active when it has no active neighbour, when its
    /// active neighbours are not connected to each other through active neurons next to it, or
    /// when a silent band neighbour would lose its last active neighbour. So a corridor narrower than twice the clearance keeps a line of active neurons
    /// (the ones farthest from its walls), every free neuron keeps an active neighbour or stays
    /// active itself, and two free cells connected in the map stay connected through active
    /// neurons; only wide passages get the full clearance.
    pub fn clearance_mask(
        &self,
        disc: &dyn Discretization,
        threshold: f64,
        widen: &[f64],
    ) -> Vec<bool> {
        let zero = vec![0.0; disc.dim()];
        let hard: Vec<bool> = self
            .activity_widened(disc, &zero)
            .iter()
            .map(|a| *a <= threshold)
            .collect();
        if widen.iter().all(|w| *w <= 0.0) || self.items.is_empty() {
            return hard;
        }
        let soft = self.activity_widened(disc, widen);
        // the band, most covered (nearest the obstacles) first
        let mut band: Vec<usize> = (0..disc.len())
            .filter(|&i| hard[i] && soft[i] > threshold)
            .collect();
        band.sort_by(|&a, &b| soft[b].total_cmp(&soft[a]).then(a.cmp(&b)));
        let mut mask = hard.clone();
        for i in band {
            if silencing_keeps_connectivity(disc, &hard, &mask, i) {
                mask[i] = false;
            }
        }
        mask
    }
    fn coverage(&self, o: &Obstacle, c: &[f64], h: &[f64]) -> f64 {
        match o {
            Obstacle::Box { lower, upper } => (0..c.len())
                .map(|a| {
                    let lo = (c[a] - h[a] / 2.0).max(lower[a]);
                    let hi = (c[a] + h[a] / 2.0).min(upper[a]);
                    let part = (hi - lo) / h[a];
                    if part > 1e-9 {
                        part
                    } else {
                        0.0
                    }
                })
                .product(),
            Obstacle::Ball { center, radius } => {
                // Signed distance from the cell centre to the sphere, in units of the cell's
                // half-diagonal: an estimate that is 0 exactly when the cell cannot touch the ball.
                let half_diag = h.iter().map(|x| (x / 2.0).powi(2)).sum::<f64>().sqrt();
                // nearest point of the cell to the centre decides whether they touch
                let near2: f64 = (0..c.len())
                    .map(|a| {
                        let d = (center[a] - c[a]).abs() - h[a] / 2.0;
                        d.max(0.0).powi(2)
                    })
                    .sum();
                if near2 >= radius * radius {
                    return 0.0;
                }
                let d = c
                    .iter()
                    .zip(center)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    .sqrt();
                ((radius - d) / (2.0 * half_diag) + 0.5).clamp(1e-6, 1.0)
            }
            Obstacle::Grid(g) => {
                let n = c.len();
                let mut lo = [0usize; 16];
                let mut hi = [0usize; 16];
                let mut gh = [0.0f64; 16];
                for a in 0..n {
                    gh[a] = (self.upper[a] - self.lower[a]) / g.shape[a] as f64;
                    let t0 = (c[a] - h[a] / 2.0 - self.lower[a]) / gh[a];
                    let t1 = (c[a] + h[a] / 2.0 - self.lower[a]) / gh[a];
                    lo[a] = (t0.floor().max(0.0) as usize).min(g.shape[a] - 1);
                    hi[a] = ((t1.ceil() as usize).saturating_sub(1)).clamp(lo[a], g.shape[a] - 1);
                }
                let mut total = 0.0;
                let mut k = lo;
                loop {
                    if g.flag(&k[..n]) {
                        let mut f = 1.0;
                        for a in 0..n {
                            let cell_lo = self.lower[a] + k[a] as f64 * gh[a];
                            let l = (c[a] - h[a] / 2.0).max(cell_lo);
                            let u = (c[a] + h[a] / 2.0).min(cell_lo + gh[a]);
                            let part = (u - l) / h[a];
                            // a sliver from rounding at a shared cell face is no overlap
                            f *= if part > 1e-9 { part } else { 0.0 };
                        }
                        total += f;
                    }
                    let mut a = 0;
                    loop {
                        if a == n {
                            return total.min(1.0);
                        }
                        if k[a] < hi[a] {
                            k[a] += 1;
                            break;
                        }
                        k[a] = lo[a];
                        a += 1;
                    }
                }
            }
        }
    }
}

/// True when neuron `i` (active in `mask`) can fall silent without changing how free space is
/// connected (see [`Obstacles::clearance_mask`]).
fn silencing_keeps_connectivity(
    disc: &dyn Discretization,
    hard: &[bool],
    mask: &[bool],
    i: usize,
) -> bool {
    let mut nbrs = Vec::new();
    let mut silent_free = Vec::new();
    disc.for_each_neighbour(i, &mut |j| {
        if mask[j] {
            nbrs.push(j);
        } else if hard[j] {
            silent_free.push(j);
        }
    });
    if nbrs.is_empty() {
        return false; // an isolated pocket of free space keeps its neuron
    }
    // a silent free neighbour must keep an active neighbour besides i
    for &k in &silent_free {
        let mut other = false;
        disc.for_each_neighbour(k, &mut |j| other |= j != i && mask[j]);
        if !other {
            return false;
        }
    }
    // the active neighbours must stay connected through active neurons next to i (within one
    // spacing of it along every axis)
    let n = disc.dim();
    let ci = disc.centre_vec(i);
    let h = disc.spacing().to_vec();
    let mut c = vec![0.0; n];
    let mut near = |j: usize| {
        disc.centre(j, &mut c);
        (0..n).all(|a| (c[a] - ci[a]).abs() <= h[a] * (1.0 + 1e-9))
    };
    let mut seen = vec![nbrs[0]];
    let mut stack = vec![nbrs[0]];
    while let Some(v) = stack.pop() {
        let mut next = Vec::new();
        disc.for_each_neighbour(v, &mut |j| {
            if j != i && mask[j] && !seen.contains(&j) {
                next.push(j);
            }
        });
        for j in next {
            if near(j) {
                seen.push(j);
                stack.push(j);
            }
        }
    }
    nbrs.iter().all(|j| seen.contains(j))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;

    #[test]
    fn movingai_parses_and_aligns() {
        let text = "type octile\nheight 2\nwidth 3\nmap\n.@.\n..T\n";
        let g = OccupancyGrid::parse_movingai("t", text).unwrap();
        assert_eq!(g.shape(), &[3, 2]);
        assert_eq!(g.occupied(), &[false, true, false, false, false, true]);
        let l = Lattice::new(&[0.0, 0.0], &[3.0, 2.0], &[3, 2], false).unwrap();
        let obs = Obstacles::new(l.lower(), l.upper(), vec![Obstacle::Grid(g)]).unwrap();
        assert_eq!(
            obs.active_mask(&l, 0.0, 0.0),
            vec![true, false, true, true, true, false]
        );
        assert!(obs.contains(&[1.5, 0.5]));
        assert!(!obs.contains(&[0.5, 0.5]));
    }

    #[test]
    fn a_clearance_silences_the_band_but_keeps_every_passage_and_dead_end() {
        // 9 x 5 map: a wall at x = 4 with a door one cell wide at y = 2, a dead end in the wall
        let rows = [
            "....#....",
            "....#....",
            ".........",
            "....#....",
            "....#....",
        ];
        let occupied: Vec<bool> = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| b == b'#'))
            .collect();
        let g = OccupancyGrid::new(vec![9, 5], occupied).unwrap();
        let l = Lattice::new(&[0.0, 0.0], &[9.0, 5.0], &[9, 5], false).unwrap();
        let obs = Obstacles::new(l.lower(), l.upper(), vec![Obstacle::Grid(g)]).unwrap();
        let hard = obs.clearance_mask(&l, 0.0, &[0.0, 0.0]);
        assert_eq!(hard.iter().filter(|m| !**m).count(), 4);
        let clear = obs.clearance_mask(&l, 0.0, &[1.0, 1.0]);
        // the door and the cells before it stay: the two rooms stay connected
        let f = crate::model::freespace::FreeSpace::new(&l, &clear).unwrap();
        assert_eq!(f.component_count(), 1);
        assert!(clear[l.index(&[4, 2])]);
        // cells next to the wall far from the door fall silent; cells two away do not
        assert!(!clear[l.index(&[3, 0])] && !clear[l.index(&[5, 4])]);
        assert!(clear[l.index(&[1, 0])] && clear[l.index(&[7, 4])]);
        // every silent free cell keeps an active neighbour (a plant can start there)
        for i in 0..l.len() {
            if hard[i] && !clear[i] {
                let mut active = false;
                l.for_each_neighbour(i, &mut |j| active |= clear[j]);
                assert!(active, "neuron {i}");
            }
        }
    }

    #[test]
    fn malformed_maps_are_named() {
        for bad in [
            "type octile\nheight 2\nwidth 3\nmap\n.@.\n",
            "type octile\nheight 2\nwidth 3\nmap\n.@.\n.x.\n",
            "type octile\nheight 2\nwidth 3\nmap\n.@\n...\n",
            "height two\nwidth 3\nmap\n",
            "type octile\nheight 1\nwidth 1\n",
        ] {
            let e = OccupancyGrid::parse_movingai("bad.map", bad).unwrap_err();
            assert!(matches!(e, ModelError::Map { .. }), "{e}");
            assert!(e.to_string().contains("bad.map"));
        }
    }

    #[test]
    fn ros_map_reads_pgm_and_yaml() {
        let dir = std::env::temp_dir().join(format!("np-ros-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // 3x2 image: top row black (occupied) at x=0, bottom row white but an unknown (205,
        // map_server's grey) cell at x=2
        let mut pgm = b"P5\n# c\n3 2\n255\n".to_vec();
        pgm.extend_from_slice(&[0, 254, 254, 254, 254, 205]);
        std::fs::write(dir.join("m.pgm"), &pgm).unwrap();
        std::fs::write(
            dir.join("m.yaml"),
            "image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .unwrap();
        let m = OccupancyGrid::read_ros(&dir.join("m.yaml")).unwrap();
        assert_eq!(m.lower, vec![-1.0, 2.0]);
        assert_eq!(m.upper, vec![0.5, 3.0]);
        // image row 0 is the top, i.e. y index 1
        assert_eq!(m.grid.occupied(), &[false, false, true, true, false, false]);
        std::fs::write(dir.join("bad.yaml"), "image: m.pgm\nresolution: -1\n").unwrap();
        assert!(OccupancyGrid::read_ros(&dir.join("bad.yaml")).is_err());
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn box_and_ball_activity() {
        let l = Lattice::unit(2, 10).unwrap();
        let obs = Obstacles::new(
            l.lower(),
            l.upper(),
            vec![
                Obstacle::Box {
                    lower: vec![0.4, 0.4],
                    upper: vec![0.6, 0.6],
                },
                Obstacle::Ball {
                    center: vec![0.15, 0.85],
                    radius: 0.01,
                },
            ],
        )
        .unwrap();
        let m = obs.active_mask(&l, 0.0, 0.0);
        assert_eq!(m.iter().filter(|a| !**a).count(), 5);
        assert!(!m[l.nearest(&[0.45, 0.45])]);
        assert!(!m[l.nearest(&[0.15, 0.85])]);
        assert!(obs.contains(&[0.5, 0.5]) && !obs.contains(&[0.3, 0.5]));
        assert!(Obstacles::new(
            l.lower(),
            l.upper(),
            vec![Obstacle::Ball {
                center: vec![0.0, 0.0],
                radius: f64::NAN
            }]
        )
        .is_err());
    }
}
