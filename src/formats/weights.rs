//! Learned command connections on disk: safetensors files with metadata, atomic saves, checked
//! loads, and a directory of named weights shared between sessions.
//!
//! ## File format
//!
//! A weights file is a [safetensors](https://github.com/huggingface/safetensors) file, readable with
//! `safetensors.numpy.load_file(path)`: an 8-byte little-endian header length, a JSON header, then
//! the raw tensor bytes. Tensors:
//!
//! - `commands`: `F64 [connection_ids, m]`, row-major, the command vector `u_ij` of every directed
//!   connection id of the lattice (zero where a connection was never trained);
//! - `mass` (optional): `F64 [connection_ids]`, the accumulated gate per connection.
//!
//! The header's `__metadata__` string map holds (all values strings; lists and objects as JSON):
//! `format` (`neuropilot-weights`), `format_version` (`1`), `lower`, `upper`, `cells`, `diagonal`,
//! `rf_width`, `rf_cutoff`, `dim`, `controls`, `connection_ids`, `plant`, `samples`, `rule`,
//! `schedule`, `seed`, `created_unix`, and `checksum`.
//!
//! The checksum is CRC-32 (IEEE, as in zlib/PNG), written `crc32:xxxxxxxx`, over: every other
//! metadata entry in key order, key then value, each as a netstring `LEN:BYTES,`; then every
//! tensor in name order, its name, then the compact JSON of its `dtype`, `shape` and
//! `data_offsets` (e.g. `"F64"`, `[1600,4]`, `[0,51200]`), each as a netstring; then the tensor
//! bytes. (`clients/python/tests/test_weights.py` recomputes it with `zlib.crc32`.) CRC-32 detects every single-byte and
//! every burst error up to 32 bits; it guards against corruption, not against tampering.
//!
//! Files are read with the `safetensors` crate (header, offsets and sizes validated there) and
//! written here byte for byte reproducibly (see [`to_bytes`]); the checksum and the metadata schema
//! are this module's.
//!
//! ## Atomic saves
//!
//! [`save`] writes a temporary file in the destination's directory (`.NAME.tmp-PID-N`), fsyncs it,
//! renames it over the destination and fsyncs the directory. A crash at any point leaves either
//! the previous file or the new one, never a mix; leftover temporaries start with `.` and are
//! ignored by [`WeightsDir`]. [`PendingSave`] exposes the two halves (write, commit) so that tests
//! can stop between them.

use crate::model::coding::CoarseCoder;
use crate::model::control::CommandTable;
use crate::model::grid::{Discretization, Lattice};
use crate::model::learning::{Learner, Rule, Schedule};
use crate::model::ModelError;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

/// The `format` metadata value.
pub const FORMAT: &str = "neuropilot-weights";
/// The current format version (the `format_version` metadata value).
pub const FORMAT_VERSION: u32 = 1;
/// File extension of weights files.
pub const EXTENSION: &str = "safetensors";

/// What can go wrong saving or loading weights; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// Reading, writing, renaming or syncing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The system error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a (supported) neuropilot safetensors weights file.
    #[error("{path}: not a valid weights file: {why}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// The stored CRC-32 checksum does not match the contents: the file is corrupt.
    #[error("{path}: checksum mismatch (CRC-32 stored {stored}, computed {computed}): the file is corrupt")]
    Checksum {
        /// The file.
        path: String,
        /// The checksum in the metadata.
        stored: String,
        /// The checksum of the contents.
        computed: String,
    },
    /// The weights were learned for another lattice, receptive field or plant.
    #[error("{path}: weights do not fit this session: {field} is {found} in the file, the session needs {expected}")]
    Mismatch {
        /// The file.
        path: String,
        /// The field that differs (`cells`, `lower`, `controls`, `rf_width`, ...).
        field: String,
        /// The session's value.
        expected: String,
        /// The file's value.
        found: String,
    },
    /// No weights of that name in the directory.
    #[error("no weights called {name:?} in {dir} (known: {known:?})")]
    NotFound {
        /// The name asked for.
        name: String,
        /// The directory.
        dir: String,
        /// The names present.
        known: Vec<String>,
    },
    /// A weights file, or weights to save, larger than the store allows.
    #[error("{path}: {bytes} bytes of weights; this store allows {max}")]
    TooLarge {
        /// The file.
        path: String,
        /// Its size (or the size the weights would take).
        bytes: u64,
        /// The store's limit.
        max: u64,
    },
    /// Weights of that name exist and the save was not asked to replace them.
    #[error("weights called {name:?} exist already")]
    Exists {
        /// The name.
        name: String,
    },
    /// A save under a new name when the store already holds as many names as it may.
    #[error("the store holds {count} names of weights, as many as it may ({max})")]
    TooManyNames {
        /// Names held now.
        count: usize,
        /// The most it may hold.
        max: usize,
    },
    /// A weights name that is not a plain file stem.
    #[error("invalid weights name {name:?}: use letters, digits, '_', '-' and '.', not starting with '.', at most 255 characters")]
    BadName {
        /// The name.
        name: String,
    },
    /// The model rejected the contents (e.g. a non-finite command).
    #[error("{path}: {source}")]
    Model {
        /// The file.
        path: String,
        /// The model's error.
        #[source]
        source: ModelError,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> WeightsError + '_ {
    move |source| WeightsError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The lattice the weights belong to.
#[derive(Debug, Clone, PartialEq)]
pub struct LatticeSpec {
    /// Lower corner of the box.
    pub lower: Vec<f64>,
    /// Upper corner of the box.
    pub upper: Vec<f64>,
    /// Neurons per axis.
    pub cells: Vec<usize>,
    /// Diagonal neighbours.
    pub diagonal: bool,
}

impl LatticeSpec {
    /// The spec of a lattice.
    pub fn of(lattice: &Lattice) -> Self {
        LatticeSpec {
            lower: lattice.lower().to_vec(),
            upper: lattice.upper().to_vec(),
            cells: lattice.cells().to_vec(),
            diagonal: lattice.diagonal(),
        }
    }

    /// The spec recovered from any regular discretization through the [`Discretization`] trait:
    /// cells from box size over spacing, diagonal from the neighbour count (`3^n − 1` vs `2n`).
    /// This is what a server holding only `&dyn Discretization` can check against.
    pub fn from_discretization(disc: &dyn Discretization) -> Self {
        let n = disc.dim();
        let (lo, up, h) = (disc.lower(), disc.upper(), disc.spacing());
        LatticeSpec {
            lower: lo.to_vec(),
            upper: up.to_vec(),
            cells: (0..n)
                .map(|a| ((up[a] - lo[a]) / h[a]).round() as usize)
                .collect(),
            diagonal: n > 1 && disc.max_neighbours() > 2 * n,
        }
    }

    /// The lattice itself.
    pub fn lattice(&self) -> Result<Lattice, ModelError> {
        Lattice::new(&self.lower, &self.upper, &self.cells, self.diagonal)
    }
}

/// What a session requires of weights: checked on load, each field named when it differs.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// The session's lattice.
    pub lattice: LatticeSpec,
    /// Control neurons m of the session's plant.
    pub controls: usize,
    /// Receptive field (width, cutoff); `None` = not checked (the caller does not know it).
    pub receptive_field: Option<(f64, f64)>,
}

impl SessionSpec {
    /// The spec of a session on `lattice` with `coder` and `controls` control neurons.
    pub fn new(lattice: &Lattice, coder: &CoarseCoder, controls: usize) -> Self {
        SessionSpec {
            lattice: LatticeSpec::of(lattice),
            controls,
            receptive_field: Some(receptive_field(coder)),
        }
    }
}

/// (width, cutoff) of a coarse coder.
pub fn receptive_field(coder: &CoarseCoder) -> (f64, f64) {
    (coder.width(), coder.radius() / coder.width())
}

/// Everything stored besides the tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsMeta {
    /// The lattice.
    pub lattice: LatticeSpec,
    /// Receptive-field width (lattice spacings).
    pub rf_width: f64,
    /// Receptive-field cutoff (widths).
    pub rf_cutoff: f64,
    /// Control neurons m.
    pub controls: usize,
    /// The plant learned against ([`crate::model::plant::Plant::describe`]).
    pub plant: String,
    /// Babbling samples seen.
    pub samples: u64,
    /// The learning rule (`hebbian`, `regression`, `gated`, `printed`).
    pub rule: String,
    /// The schedule as JSON (e.g. `{"kind":"robbins_monro","n0":0.0}`).
    pub schedule: String,
    /// Seed of the babbling.
    pub seed: u64,
    /// Seconds since the Unix epoch when saved (0 = unknown).
    pub created_unix: u64,
}

impl WeightsMeta {
    /// Metadata for weights learned by `learner` on `lattice` with `coder` against `plant`.
    pub fn for_learner(
        lattice: &Lattice,
        coder: &CoarseCoder,
        learner: &Learner,
        controls: usize,
        plant: &str,
        seed: u64,
    ) -> Self {
        let (rf_width, rf_cutoff) = receptive_field(coder);
        WeightsMeta {
            lattice: LatticeSpec::of(lattice),
            rf_width,
            rf_cutoff,
            controls,
            plant: plant.to_string(),
            samples: learner.samples(),
            rule: rule_name(learner.rule()).to_string(),
            schedule: serde_json::to_string(&learner.schedule()).unwrap_or_default(),
            seed,
            created_unix: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
        }
    }

    /// Checks that these weights fit `spec`; the first field that differs is named.
    pub fn check(&self, path: &str, spec: &SessionSpec) -> Result<(), WeightsError> {
        let mismatch = |field: &str, expected: String, found: String| WeightsError::Mismatch {
            path: path.to_string(),
            field: field.to_string(),
            expected,
            found,
        };
        let (a, b) = (&spec.lattice, &self.lattice);
        if a.cells != b.cells {
            return Err(mismatch(
                "cells",
                format!("{:?}", a.cells),
                format!("{:?}", b.cells),
            ));
        }
        if !close(&a.lower, &b.lower) {
            return Err(mismatch(
                "lower",
                format!("{:?}", a.lower),
                format!("{:?}", b.lower),
            ));
        }
        if !close(&a.upper, &b.upper) {
            return Err(mismatch(
                "upper",
                format!("{:?}", a.upper),
                format!("{:?}", b.upper),
            ));
        }
        if a.diagonal != b.diagonal {
            return Err(mismatch(
                "diagonal",
                a.diagonal.to_string(),
                b.diagonal.to_string(),
            ));
        }
        if spec.controls != self.controls {
            return Err(mismatch(
                "controls",
                spec.controls.to_string(),
                self.controls.to_string(),
            ));
        }
        if let Some((w, c)) = spec.receptive_field {
            if !close(&[w], &[self.rf_width]) {
                return Err(mismatch(
                    "rf_width",
                    w.to_string(),
                    self.rf_width.to_string(),
                ));
            }
            if !close(&[c], &[self.rf_cutoff]) {
                return Err(mismatch(
                    "rf_cutoff",
                    c.to_string(),
                    self.rf_cutoff.to_string(),
                ));
            }
        }
        Ok(())
    }

    fn to_map(&self, ids: usize) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", FORMAT.into());
        put("format_version", FORMAT_VERSION.to_string());
        put("lower", json!(self.lattice.lower).to_string());
        put("upper", json!(self.lattice.upper).to_string());
        put("cells", json!(self.lattice.cells).to_string());
        put("diagonal", self.lattice.diagonal.to_string());
        put("dim", self.lattice.cells.len().to_string());
        put("rf_width", json!(self.rf_width).to_string());
        put("rf_cutoff", json!(self.rf_cutoff).to_string());
        put("controls", self.controls.to_string());
        put("connection_ids", ids.to_string());
        put("plant", self.plant.clone());
        put("samples", self.samples.to_string());
        put("rule", self.rule.clone());
        put("schedule", self.schedule.clone());
        put("seed", self.seed.to_string());
        put("created_unix", self.created_unix.to_string());
        m
    }

    fn from_map(path: &str, m: &BTreeMap<String, String>) -> Result<Self, WeightsError> {
        let fmt = |why: String| WeightsError::Format {
            path: path.to_string(),
            why,
        };
        let get = |k: &str| {
            m.get(k)
                .ok_or_else(|| fmt(format!("metadata has no {k:?}")))
        };
        fn parse<T: serde::de::DeserializeOwned>(
            k: &str,
            v: &str,
            fmt: &dyn Fn(String) -> WeightsError,
        ) -> Result<T, WeightsError> {
            serde_json::from_str(v).map_err(|e| fmt(format!("metadata {k:?} = {v:?}: {e}")))
        }
        let p = |k: &str| -> Result<Value, WeightsError> { parse(k, get(k)?, &fmt) };
        if get("format")? != FORMAT {
            return Err(fmt(format!(
                "format is {:?}, expected {FORMAT:?}",
                get("format")?
            )));
        }
        let version: u32 = parse("format_version", get("format_version")?, &fmt)?;
        if version != FORMAT_VERSION {
            return Err(fmt(format!(
                "format version {version}; this build reads version {FORMAT_VERSION}"
            )));
        }
        let lower: Vec<f64> =
            serde_json::from_value(p("lower")?).map_err(|e| fmt(format!("lower: {e}")))?;
        let upper: Vec<f64> =
            serde_json::from_value(p("upper")?).map_err(|e| fmt(format!("upper: {e}")))?;
        let cells: Vec<usize> =
            serde_json::from_value(p("cells")?).map_err(|e| fmt(format!("cells: {e}")))?;
        Ok(WeightsMeta {
            lattice: LatticeSpec {
                lower,
                upper,
                cells,
                diagonal: parse("diagonal", get("diagonal")?, &fmt)?,
            },
            rf_width: parse("rf_width", get("rf_width")?, &fmt)?,
            rf_cutoff: parse("rf_cutoff", get("rf_cutoff")?, &fmt)?,
            controls: parse("controls", get("controls")?, &fmt)?,
            plant: get("plant")?.clone(),
            samples: parse("samples", get("samples")?, &fmt)?,
            rule: get("rule")?.clone(),
            schedule: get("schedule")?.clone(),
            seed: parse("seed", get("seed")?, &fmt)?,
            created_unix: parse("created_unix", get("created_unix")?, &fmt)?,
        })
    }
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 1e-9 * x.abs().max(y.abs()).max(1.0))
}

/// The name of a rule as stored.
pub fn rule_name(rule: Rule) -> &'static str {
    match rule {
        Rule::Hebbian => "hebbian",
        Rule::Printed => "printed",
        Rule::Gated => "gated",
        Rule::Regression => "regression",
    }
}

/// The schedule stored in metadata, parsed back.
pub fn parse_schedule(s: &str) -> Option<Schedule> {
    serde_json::from_str(s).ok()
}

/// Learned command connections with their metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    /// Metadata.
    pub meta: WeightsMeta,
    /// The command connections (shared: sessions hold clones of the `Arc`, never copies).
    pub commands: Arc<CommandTable>,
    /// Accumulated gate per connection id, when stored.
    pub mass: Option<Vec<f64>>,
}

impl Weights {
    /// Checks the shapes against the metadata (connection ids of the lattice, controls).
    pub fn validate(&self, path: &str) -> Result<(), WeightsError> {
        let fmt = |why: String| WeightsError::Format {
            path: path.to_string(),
            why,
        };
        let lattice = self
            .meta
            .lattice
            .lattice()
            .map_err(|source| WeightsError::Model {
                path: path.to_string(),
                source,
            })?;
        let ids = lattice.connection_ids();
        if self.commands.ids() != ids || self.commands_controls() != self.meta.controls {
            return Err(fmt(format!(
                "commands are [{}, {}], the lattice {:?} with {} controls needs [{ids}, {}]",
                self.commands.ids(),
                self.commands_controls(),
                self.meta.lattice.cells,
                self.meta.controls,
                self.meta.controls
            )));
        }
        if let Some(mass) = &self.mass {
            if mass.len() != ids {
                return Err(fmt(format!(
                    "mass has {} entries, expected {ids}",
                    mass.len()
                )));
            }
        }
        Ok(())
    }

    fn commands_controls(&self) -> usize {
        use crate::model::control::CommandConnections;
        self.commands.controls()
    }
}

/// The tensors of `w`: name, shape and little-endian bytes, in the order the format lays them out
/// (safetensors sorts tensors of one dtype by name).
fn tensors_of(w: &Weights) -> Vec<(&'static str, Vec<usize>, Vec<u8>)> {
    let ids = w.commands.ids();
    let m = w.commands.values.len() / ids.max(1);
    let le = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let mut out = vec![("commands", vec![ids, m], le(&w.commands.values))];
    if let Some(mass) = &w.mass {
        out.push(("mass", vec![mass.len()], le(mass)));
    }
    out
}

/// The checksummed description of one tensor: its dtype, shape and data offsets.
struct TensorLayout {
    shape: Vec<usize>,
    offsets: (usize, usize),
}

/// Serialises weights to safetensors bytes (with the checksum filled in).
///
/// Written here rather than by the crate's serializer, which lays the metadata out in hash-map
/// order: these bytes are the same for the same weights (metadata in key order, tensors by name,
/// the header padded to 8 bytes), so a saved file can be compared byte for byte. The crate reads
/// them back ([`from_bytes`]), which checks this writer against an independent reader.
pub fn to_bytes(w: &Weights) -> Result<Vec<u8>, WeightsError> {
    let tensors = tensors_of(w);
    let mut layout = BTreeMap::new();
    let mut data = Vec::new();
    for (name, shape, bytes) in &tensors {
        let begin = data.len();
        data.extend_from_slice(bytes);
        layout.insert(
            name.to_string(),
            TensorLayout {
                shape: shape.clone(),
                offsets: (begin, data.len()),
            },
        );
    }
    let mut meta = w.meta.to_map(w.commands.ids());
    let sum = checksum(&meta, &layout, &data);
    meta.insert("checksum".into(), sum);
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), json!(meta));
    for (name, t) in &layout {
        header.insert(
            name.clone(),
            json!({"dtype": "F64", "shape": t.shape, "data_offsets": [t.offsets.0, t.offsets.1]}),
        );
    }
    let mut text = Value::Object(header).to_string().into_bytes();
    while (8 + text.len()) % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + data.len());
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&data);
    Ok(out)
}

fn format_error(path: &str, e: safetensors::SafeTensorError) -> WeightsError {
    WeightsError::Format {
        path: path.to_string(),
        why: e.to_string(),
    }
}

fn checksum(
    meta: &BTreeMap<String, String>,
    tensors: &BTreeMap<String, TensorLayout>,
    data: &[u8],
) -> String {
    // netstrings (`LEN:BYTES,`) of sorted keys and values, then of each tensor's name, dtype,
    // shape and data offsets as compact JSON, then the tensor bytes
    let mut h = crc32fast::Hasher::new();
    let mut put = |b: &[u8]| {
        h.update(format!("{}:", b.len()).as_bytes());
        h.update(b);
        h.update(b",");
    };
    for (k, v) in meta {
        put(k.as_bytes());
        put(v.as_bytes());
    }
    for (name, t) in tensors {
        put(name.as_bytes());
        put(b"\"F64\"");
        put(json!(t.shape).to_string().as_bytes());
        put(json!([t.offsets.0, t.offsets.1]).to_string().as_bytes());
    }
    h.update(data);
    format!("crc32:{:08x}", h.finalize())
}

/// Parses safetensors bytes (the `path` only names the source in errors).
pub fn from_bytes(path: &str, bytes: &[u8]) -> Result<Weights, WeightsError> {
    let fmt = |why: String| WeightsError::Format {
        path: path.to_string(),
        why,
    };
    let (n, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| format_error(path, e))?;
    let data = &bytes[8 + n..];
    let meta: BTreeMap<String, String> = match header.metadata() {
        Some(m) => m.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        None => return Err(fmt("no __metadata__ (not a neuropilot weights file)".into())),
    };
    let mut layout = BTreeMap::new();
    for (name, info) in header.tensors() {
        if info.dtype != safetensors::Dtype::F64 {
            return Err(fmt(format!(
                "{name} has dtype {}, expected F64",
                info.dtype
            )));
        }
        layout.insert(
            name,
            TensorLayout {
                shape: info.shape.clone(),
                offsets: info.data_offsets,
            },
        );
    }
    let mut unsigned = meta.clone();
    let stored = unsigned
        .remove("checksum")
        .ok_or_else(|| fmt("metadata has no checksum".into()))?;
    let computed = checksum(&unsigned, &layout, data);
    if stored != computed {
        return Err(WeightsError::Checksum {
            path: path.to_string(),
            stored,
            computed,
        });
    }
    let meta = WeightsMeta::from_map(path, &meta)?;
    // offsets and shapes are validated by read_metadata
    let tensor = |name: &str| -> Option<(Vec<usize>, Vec<f64>)> {
        let t = layout.get(name)?;
        let values = data[t.offsets.0..t.offsets.1]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        Some((t.shape.clone(), values))
    };
    let (shape, values) = tensor("commands").ok_or_else(|| fmt("no commands tensor".into()))?;
    if shape.len() != 2 {
        return Err(fmt(format!(
            "commands has shape {shape:?}, expected 2 axes"
        )));
    }
    let commands = CommandTable::from_values(shape[0], shape[1], values).map_err(|source| {
        WeightsError::Model {
            path: path.to_string(),
            source,
        }
    })?;
    let mass = tensor("mass").map(|(_, v)| v);
    let w = Weights {
        meta,
        commands: Arc::new(commands),
        mass,
    };
    w.validate(path)?;
    Ok(w)
}

/// Reads and verifies a weights file (checksum, format, shapes); does not check a session spec.
pub fn read(path: &Path) -> Result<Weights, WeightsError> {
    read_at_most(path, u64::MAX)
}

/// [`read`], refusing a file of more than `max` bytes before reading it.
pub fn read_at_most(path: &Path, max: u64) -> Result<Weights, WeightsError> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(io(path))?;
    let len = file.metadata().map_err(io(path))?.len();
    if len > max {
        return Err(WeightsError::TooLarge {
            path: path.display().to_string(),
            bytes: len,
            max,
        });
    }
    // read no more than the limit even if the file grows meanwhile
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(max.min(len.saturating_add(1)))
        .read_to_end(&mut bytes)
        .map_err(io(path))?;
    from_bytes(&path.display().to_string(), &bytes)
}

/// Reads a weights file and checks that it fits `spec` (see [`WeightsMeta::check`]).
pub fn load(path: &Path, spec: &SessionSpec) -> Result<Weights, WeightsError> {
    let w = read(path)?;
    w.meta.check(&path.display().to_string(), spec)?;
    Ok(w)
}

/// A weights file written to its temporary path and fsynced, not yet renamed into place.
/// Dropping it without [`commit`](Self::commit) removes the temporary file.
#[derive(Debug)]
pub struct PendingSave {
    tmp: PathBuf,
    dest: PathBuf,
    done: bool,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl PendingSave {
    /// Writes `w` to a temporary file next to `dest` and fsyncs it.
    pub fn write(dest: &Path, w: &Weights) -> Result<Self, WeightsError> {
        w.validate(&dest.display().to_string())?;
        let bytes = to_bytes(w)?;
        let dir = parent(dest);
        let name = dest
            .file_name()
            .ok_or_else(|| WeightsError::Format {
                path: dest.display().to_string(),
                why: "not a file path".into(),
            })?
            .to_string_lossy();
        let tmp = dir.join(format!(
            ".{name}.tmp-{}-{}",
            std::process::id(),
            TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let pending = PendingSave {
            tmp,
            dest: dest.to_path_buf(),
            done: false,
        };
        let mut f = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&pending.tmp)
            .map_err(io(&pending.tmp))?;
        f.write_all(&bytes).map_err(io(&pending.tmp))?;
        f.sync_all().map_err(io(&pending.tmp))?;
        Ok(pending)
    }

    /// The temporary file's path.
    pub fn temp_path(&self) -> &Path {
        &self.tmp
    }

    /// Renames the temporary file over the destination and fsyncs the directory.
    pub fn commit(mut self) -> Result<(), WeightsError> {
        std::fs::rename(&self.tmp, &self.dest).map_err(io(&self.dest))?;
        self.done = true;
        Self::sync_dir(&self.dest)
    }

    /// Puts the temporary file in place only if nothing is at the destination (atomically, by a
    /// hard link, so another process saving the same name at once cannot be overwritten either):
    /// [`WeightsError::Exists`] when something is.
    pub fn commit_new(self, name: &str) -> Result<(), WeightsError> {
        match std::fs::hard_link(&self.tmp, &self.dest) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(WeightsError::Exists {
                    name: name.to_string(),
                })
            }
            Err(e) => return Err(io(&self.dest)(e)),
        }
        // the temporary name goes when `self` drops; the file stays under its destination
        Self::sync_dir(&self.dest)
    }

    fn sync_dir(dest: &Path) -> Result<(), WeightsError> {
        let dir = parent(dest);
        // directories cannot be opened for syncing everywhere; where they can, a failure is real
        if let Ok(d) = File::open(&dir) {
            d.sync_all().map_err(io(&dir))?;
        }
        Ok(())
    }
}

impl Drop for PendingSave {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn parent(p: &Path) -> PathBuf {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Saves `w` to `dest` atomically (temporary file, fsync, rename, fsync of the directory).
pub fn save(dest: &Path, w: &Weights) -> Result<(), WeightsError> {
    PendingSave::write(dest, w)?.commit()
}

/// Checks a weights name: a plain file stem.
pub fn check_name(name: &str) -> Result<(), WeightsError> {
    let ok = !name.is_empty()
        && name.len() <= 255
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(WeightsError::BadName {
            name: name.chars().take(64).collect(),
        })
    }
}

/// What tells one version of a file from the next: an atomic save renames a new file over the
/// old one, so its inode changes even when its size and modification time do not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileStamp {
    inode: u64,
    len: u64,
    modified: Option<std::time::SystemTime>,
}

impl FileStamp {
    fn of(path: &Path) -> Option<FileStamp> {
        let md = std::fs::metadata(path).ok()?;
        #[cfg(unix)]
        let inode = std::os::unix::fs::MetadataExt::ino(&md);
        #[cfg(not(unix))]
        let inode = 0;
        Some(FileStamp {
            inode,
            len: md.len(),
            modified: md.modified().ok(),
        })
    }
}

/// One name's current weights, swappable: readers take a snapshot `Arc`, writers replace it.
#[derive(Debug)]
pub struct WeightsSlot {
    current: RwLock<(u64, Arc<Weights>)>,
}

impl WeightsSlot {
    fn new(w: Weights) -> Self {
        WeightsSlot {
            current: RwLock::new((1, Arc::new(w))),
        }
    }

    /// The current weights and their version (starting at 1, +1 per publish). A session checks
    /// the version each tick (one uncontended read lock) and swaps its commands when it changed.
    pub fn current(&self) -> (u64, Arc<Weights>) {
        let g = self.current.read().unwrap_or_else(|e| e.into_inner());
        (g.0, g.1.clone())
    }

    fn replace(&self, w: Weights) -> u64 {
        let mut g = self.current.write().unwrap_or_else(|e| e.into_inner());
        g.0 += 1;
        g.1 = Arc::new(w);
        g.0
    }
}

/// The weights files of one directory, served by name (the file stem), for
/// `neuropilot serve --weights DIR`.
///
/// Files are read lazily on first use and kept; every session asking for a name gets the same
/// `Arc<CommandTable>` (no copies). [`publish`](Self::publish) saves new weights atomically and
/// then swaps them in under a write lock, so a reader sees either the old or the new weights,
/// whole. A `std` `RwLock<Arc<_>>` is used rather than `arc-swap`: readers take it once per
/// session or per tick, not per neuron, so the lock is never hot, and no dependency is added.
///
/// The service serves it through its `WeightsStore` trait (`neuropilot serve --weights DIR`; the
/// impl is in `src/service/weights.rs`, mapping every error to FAILED_PRECONDITION), and sessions
/// follow a name's [`WeightsSlot`] so a publish reaches them at their next tick.
#[derive(Debug)]
pub struct WeightsDir {
    dir: PathBuf,
    slots: RwLock<HashMap<String, Arc<WeightsSlot>>>,
    /// The file each slot was last read from or saved to: another process sharing the directory
    /// (a replica) may save over it, which [`WeightsDir::slot`] notices by the stamp.
    stamps: std::sync::Mutex<HashMap<String, FileStamp>>,
    max_bytes: u64,
    /// Held from a save through its publish, so that the files and the slots agree.
    publishing: std::sync::Mutex<()>,
}

impl WeightsDir {
    /// Serves the files of `dir` (which must exist).
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, WeightsError> {
        let dir = dir.into();
        let md = std::fs::metadata(&dir).map_err(io(&dir))?;
        if !md.is_dir() {
            return Err(WeightsError::Io {
                path: dir.display().to_string(),
                source: std::io::Error::new(std::io::ErrorKind::NotADirectory, "not a directory"),
            });
        }
        Ok(WeightsDir {
            dir,
            slots: RwLock::new(HashMap::new()),
            stamps: std::sync::Mutex::new(HashMap::new()),
            max_bytes: u64::MAX,
            publishing: std::sync::Mutex::new(()),
        })
    }

    /// Refuses (with [`WeightsError::TooLarge`]) to read or save weights of more than `bytes`.
    pub fn with_max_bytes(mut self, bytes: u64) -> Self {
        self.max_bytes = bytes;
        self
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file holding `name`.
    pub fn path_of(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.{EXTENSION}"))
    }

    /// The names present: stems of `*.safetensors` files (temporaries and hidden files skipped)
    /// and the names sessions still follow, sorted. A name whose file was removed is forgotten
    /// once no session follows it.
    pub fn names(&self) -> Vec<String> {
        {
            let mut slots = self.slots.write().unwrap_or_else(|e| e.into_inner());
            slots.retain(|name, slot| Arc::strong_count(slot) > 1 || self.path_of(name).exists());
        }
        let mut out: Vec<String> = std::fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let p = e.path();
                (p.extension()? == EXTENSION)
                    .then(|| p.file_stem()?.to_str().map(str::to_string))
                    .flatten()
            })
            .filter(|n| check_name(n).is_ok())
            .collect();
        let slots = self.slots.read().unwrap_or_else(|e| e.into_inner());
        out.extend(slots.keys().cloned());
        out.sort();
        out.dedup();
        out
    }

    /// The slot of `name`, reading its file on first use, and again when the file changed since
    /// (another process sharing the directory saved over it): the slot then holds the file's
    /// weights under a new version, which the sessions that follow it take up.
    pub fn slot(&self, name: &str) -> Result<Arc<WeightsSlot>, WeightsError> {
        check_name(name)?;
        let path = self.path_of(name);
        let cached = self
            .slots
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(name)
            .cloned();
        if let Some(s) = cached {
            let now = FileStamp::of(&path);
            let known = self.stamp(name);
            if now.is_some() && now != known {
                let _publishing = self.publishing.lock().unwrap_or_else(|e| e.into_inner());
                // a save of ours may have landed meanwhile: look again under the lock
                let now = FileStamp::of(&path);
                if now.is_some() && now != self.stamp(name) {
                    let w = read_at_most(&path, self.max_bytes)?;
                    s.replace(w);
                    self.set_stamp(name, now);
                }
            }
            return Ok(s);
        }
        let stamp = FileStamp::of(&path);
        let w = match read_at_most(&path, self.max_bytes) {
            Ok(w) => w,
            Err(WeightsError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                return Err(WeightsError::NotFound {
                    name: name.to_string(),
                    dir: self.dir.display().to_string(),
                    known: self.names(),
                })
            }
            Err(e) => return Err(e),
        };
        // read outside the lock; if another reader won the race, keep its slot
        let mut slots = self.slots.write().unwrap_or_else(|e| e.into_inner());
        let slot = slots
            .entry(name.to_string())
            .or_insert_with(|| {
                self.set_stamp(name, stamp);
                Arc::new(WeightsSlot::new(w))
            })
            .clone();
        Ok(slot)
    }

    fn stamp(&self, name: &str) -> Option<FileStamp> {
        self.stamps
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(name)
            .copied()
    }

    fn set_stamp(&self, name: &str, stamp: Option<FileStamp>) {
        let mut stamps = self.stamps.lock().unwrap_or_else(|e| e.into_inner());
        match stamp {
            Some(s) => stamps.insert(name.to_string(), s),
            None => stamps.remove(name),
        };
    }

    /// The weights called `name`, checked against `spec`.
    pub fn get(&self, name: &str, spec: &SessionSpec) -> Result<Arc<Weights>, WeightsError> {
        let (_, w) = self.slot(name)?.current();
        w.meta
            .check(&self.path_of(name).display().to_string(), spec)?;
        Ok(w)
    }

    /// The command connections called `name`, checked against `spec` (shared, not copied).
    pub fn commands(
        &self,
        name: &str,
        spec: &SessionSpec,
    ) -> Result<Arc<CommandTable>, WeightsError> {
        Ok(self.get(name, spec)?.commands.clone())
    }

    /// Saves `w` as `name` atomically, then publishes it to every reader of the name; returns
    /// the new version. If the save fails, nothing is published and the old file stays.
    pub fn publish(&self, name: &str, w: Weights) -> Result<u64, WeightsError> {
        self.publish_with(name, w, true, usize::MAX)
    }

    /// True when `name` holds weights: a file, or weights sessions follow.
    pub fn exists(&self, name: &str) -> bool {
        self.path_of(name).exists()
            || self
                .slots
                .read()
                .unwrap_or_else(|e| e.into_inner())
                .get(name)
                .is_some_and(|slot| Arc::strong_count(slot) > 1)
    }

    /// Whether a save under `name` may go ahead: [`WeightsError::Exists`] when the name holds
    /// weights and `overwrite` is false, [`WeightsError::TooManyNames`] when it is a new name
    /// and the store holds `max_names` already.
    pub fn check_save(
        &self,
        name: &str,
        overwrite: bool,
        max_names: usize,
    ) -> Result<(), WeightsError> {
        check_name(name)?;
        if self.exists(name) {
            return if overwrite {
                Ok(())
            } else {
                Err(WeightsError::Exists {
                    name: name.to_string(),
                })
            };
        }
        let count = self.names().len();
        if count >= max_names {
            return Err(WeightsError::TooManyNames {
                count,
                max: max_names,
            });
        }
        Ok(())
    }

    /// [`WeightsDir::publish`] under the rules of [`WeightsDir::check_save`], checked again
    /// under the store's publishing lock (another save may have come first), and without
    /// `overwrite` put in place only where no file is (atomically).
    pub fn publish_with(
        &self,
        name: &str,
        w: Weights,
        overwrite: bool,
        max_names: usize,
    ) -> Result<u64, WeightsError> {
        check_name(name)?;
        let bytes = 8 * (w.commands.values.len() + w.mass.as_ref().map_or(0, |m| m.len())) as u64;
        if bytes > self.max_bytes {
            return Err(WeightsError::TooLarge {
                path: self.path_of(name).display().to_string(),
                bytes,
                max: self.max_bytes,
            });
        }
        let _publishing = self.publishing.lock().unwrap_or_else(|e| e.into_inner());
        self.check_save(name, overwrite, max_names)?;
        let pending = PendingSave::write(&self.path_of(name), &w)?;
        if overwrite {
            pending.commit()?;
        } else {
            pending.commit_new(name)?;
        }
        self.set_stamp(name, FileStamp::of(&self.path_of(name)));
        let mut slots = self.slots.write().unwrap_or_else(|e| e.into_inner());
        match slots.get(name) {
            Some(s) => Ok(s.replace(w)),
            None => {
                slots.insert(name.to_string(), Arc::new(WeightsSlot::new(w)));
                Ok(1)
            }
        }
    }
}
