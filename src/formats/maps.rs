//! Map files into occupancy grids: Moving AI `.map` files and ROS map_server maps (a YAML file
//! naming a PGM image; the image is read with `image`, the YAML with `yaml-rust2`).
//!
//! Conventions: axis 0 is x, axis 1 is y. In a Moving AI file, cell `(x, y)` is column x of row y
//! exactly as in the file, so a scenario's `(x, y)` is grid cell `(x, y)`. In a ROS map, row 0 of
//! the image is the top, i.e. the largest y, as map_server defines it.

use crate::model::obstacles::OccupancyGrid;
use std::path::Path;
use yaml_rust2::{Yaml, YamlLoader};

/// Why a map could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    /// The file could not be read.
    #[error("{path}: {why}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        why: String,
    },
    /// The file is malformed.
    #[error("map {source_name}: {why}")]
    Malformed {
        /// The file (or another name for the text).
        source_name: String,
        /// What is wrong, with the line where it helps.
        why: String,
    },
}

impl From<MapError> for crate::model::ModelError {
    fn from(e: MapError) -> Self {
        match e {
            MapError::Io { path, why } => crate::model::ModelError::Io { path, why },
            MapError::Malformed { source_name, why } => {
                crate::model::ModelError::Map { source_name, why }
            }
        }
    }
}

fn read_text(path: &Path) -> Result<String, MapError> {
    std::fs::read_to_string(path).map_err(|e| MapError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    })
}

/// Parses a Moving AI `.map` file's text (`type`, `height`, `width`, `map`, then the rows).
/// `.`, `G` and `S` are free; `@`, `O`, `T` and `W` are obstacles.
pub fn parse_movingai(name: &str, text: &str) -> Result<OccupancyGrid, MapError> {
    let bad = |line: usize, why: String| MapError::Malformed {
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
    OccupancyGrid::new(vec![width, height], occupied).map_err(|e| MapError::Malformed {
        source_name: name.to_string(),
        why: e.to_string(),
    })
}

/// Reads a Moving AI `.map` file.
pub fn read_movingai(path: &Path) -> Result<OccupancyGrid, MapError> {
    parse_movingai(&path.display().to_string(), &read_text(path)?)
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

/// The keys of a map_server YAML file this reader uses.
#[derive(Debug)]
struct RosMeta {
    image: String,
    resolution: f64,
    origin: [f64; 2],
    negate: bool,
    free_thresh: f64,
    raw: bool,
}

fn number(y: &Yaml) -> Option<f64> {
    match y {
        Yaml::Real(_) => y.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

impl RosMeta {
    fn parse(name: &str, text: &str) -> Result<Self, MapError> {
        let bad = |why: String| MapError::Malformed {
            source_name: name.to_string(),
            why,
        };
        let docs = YamlLoader::load_from_str(text).map_err(|e| bad(e.to_string()))?;
        let doc = docs
            .first()
            .ok_or_else(|| bad("the YAML file is empty".into()))?;
        let key = |k: &str| &doc[k];
        let finite = |k: &str| -> Result<Option<f64>, MapError> {
            match key(k) {
                Yaml::BadValue | Yaml::Null => Ok(None),
                y => number(y)
                    .filter(|x| x.is_finite())
                    .map(Some)
                    .ok_or_else(|| bad(format!("{k} is not a number"))),
            }
        };
        let image = key("image")
            .as_str()
            .ok_or_else(|| bad("missing image".into()))?
            .to_string();
        let resolution = finite("resolution")?.ok_or_else(|| bad("missing resolution".into()))?;
        if resolution <= 0.0 {
            return Err(bad(format!("resolution {resolution} is not positive")));
        }
        let origin: Vec<f64> = match key("origin") {
            Yaml::Array(v) => v
                .iter()
                .map(|y| number(y).filter(|x| x.is_finite()))
                .collect::<Option<_>>()
                .ok_or_else(|| bad("origin is not a list of numbers".into()))?,
            _ => return Err(bad("missing origin".into())),
        };
        if origin.len() != 3 {
            return Err(bad("origin needs [x, y, yaw]".into()));
        }
        if origin[2] != 0.0 {
            return Err(bad(
                "rotated maps (origin yaw != 0) are not supported".into()
            ));
        }
        let negate = match key("negate") {
            Yaml::Boolean(b) => *b,
            Yaml::BadValue | Yaml::Null => false,
            y => number(y).ok_or_else(|| bad("negate is not 0, 1 or a boolean".into()))? != 0.0,
        };
        let free_thresh = finite("free_thresh")?.unwrap_or(0.196);
        if !(0.0..=1.0).contains(&free_thresh) {
            return Err(bad(format!("free_thresh {free_thresh} is not in [0, 1]")));
        }
        let raw = key("mode").as_str() == Some("raw");
        Ok(RosMeta {
            image,
            resolution,
            origin: [origin[0], origin[1]],
            negate,
            free_thresh,
            raw,
        })
    }
}

/// Reads a ROS map_server map: the YAML file and the image it names (PGM, 8 or 16 bit). A cell is
/// free when its occupancy probability is below `free_thresh` (`p = (max − value) / max`, or
/// `value / max` with `negate`; in `mode: raw` the value is the occupancy in per cent); occupied
/// and unknown cells are blocked. The box is `origin` to `origin + size · resolution`; the yaw must
/// be 0.
pub fn read_ros(yaml_path: &Path) -> Result<RosMap, MapError> {
    let name = yaml_path.display().to_string();
    let meta = RosMeta::parse(&name, &read_text(yaml_path)?)?;
    let image_path = yaml_path
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(&meta.image);
    let bad_image = |why: String| MapError::Malformed {
        source_name: image_path.display().to_string(),
        why,
    };
    let bytes = std::fs::read(&image_path).map_err(|e| MapError::Io {
        path: image_path.display().to_string(),
        why: e.to_string(),
    })?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Pnm)
        .map_err(|e| bad_image(e.to_string()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 || w.saturating_mul(h) > 1 << 28 {
        return Err(bad_image(format!("size {w}x{h} is out of range")));
    }
    let luma = img.into_luma16();
    let mut occupied = vec![false; w * h];
    for (x, row, px) in luma.enumerate_pixels() {
        let (x, row) = (x as usize, row as usize);
        let value = f64::from(px.0[0]);
        let free = if meta.raw {
            // 16-bit luma of an 8-bit raw value: back to 0..255
            value / 257.0 < 100.0 * meta.free_thresh
        } else {
            let v = value / 65535.0;
            let p = if meta.negate { v } else { 1.0 - v };
            p < meta.free_thresh
        };
        occupied[(h - 1 - row) * w + x] = !free;
    }
    let grid = OccupancyGrid::new(vec![w, h], occupied).map_err(|e| bad_image(e.to_string()))?;
    let lower = vec![meta.origin[0], meta.origin[1]];
    let upper = vec![
        meta.origin[0] + w as f64 * meta.resolution,
        meta.origin[1] + h as f64 * meta.resolution,
    ];
    Ok(RosMap { grid, lower, upper })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::{Discretization, Lattice};
    use crate::model::obstacles::{Obstacle, Obstacles};

    #[test]
    fn movingai_parses_and_aligns() {
        let text = "type octile\nheight 2\nwidth 3\nmap\n.@.\n..T\n";
        let g = parse_movingai("t", text).unwrap();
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
    fn malformed_maps_are_named() {
        for bad in [
            "type octile\nheight 2\nwidth 3\nmap\n.@.\n",
            "type octile\nheight 2\nwidth 3\nmap\n.@.\n.x.\n",
            "type octile\nheight 2\nwidth 3\nmap\n.@\n...\n",
            "height two\nwidth 3\nmap\n",
            "type octile\nheight 1\nwidth 1\n",
        ] {
            let e = parse_movingai("bad.map", bad).unwrap_err();
            assert!(matches!(e, MapError::Malformed { .. }), "{e}");
            assert!(e.to_string().contains("bad.map"));
        }
        assert!(matches!(
            read_movingai(Path::new("/nonexistent.map")),
            Err(MapError::Io { .. })
        ));
    }

    #[test]
    fn ros_map_reads_pgm_and_yaml_with_unknown_cells_blocked() {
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
        let m = read_ros(&dir.join("m.yaml")).unwrap();
        assert_eq!(m.lower, vec![-1.0, 2.0]);
        assert_eq!(m.upper, vec![0.5, 3.0]);
        // image row 0 is the top, i.e. y index 1
        assert_eq!(m.grid.occupied(), &[false, false, true, true, false, false]);
        // negated: white is occupied
        std::fs::write(
            dir.join("n.yaml"),
            "image: m.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 1\n",
        )
        .unwrap();
        let n = read_ros(&dir.join("n.yaml")).unwrap();
        assert_eq!(n.grid.occupied(), &[true, true, true, false, true, true]);
        for bad in [
            "image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n",
            "image: m.pgm\nresolution: 1\norigin: [0, 0, 0.5]\n",
            "resolution: 1\norigin: [0, 0, 0]\n",
            "image: m.pgm\nresolution: 1\norigin: [0, 0]\n",
        ] {
            std::fs::write(dir.join("bad.yaml"), bad).unwrap();
            assert!(read_ros(&dir.join("bad.yaml")).is_err(), "{bad}");
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}
