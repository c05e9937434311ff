//! Control neurons and command connections (Eq. 14–16).
//!
//! The command connection from interneuron (i, j) to control neuron k is the k-th component of
//! `u_ij`; control neuron k sums interneuron outputs through them, so
//! `u = Σ_i (s_i/s) Σ_j I_ij u_ij` (Eq. 15–16, with the blob normalised so that the scale of u does
//! not depend on how many neurons code the state).

use super::error::ModelError;
use super::grid::Discretization;
use super::interneuron::{Interneuron, InterneuronOutputs};
use super::plant::{right_inverse, Plant};
use nalgebra::{DMatrix, DVector};
use std::sync::Arc;

/// A source of command connections `u_ij`.
pub trait CommandConnections: Send + Sync {
    /// Number of control neurons m.
    fn controls(&self) -> usize;

    /// Adds `Σ_units coeff · u_ij` into `out` for the interneurons `units`, which all start at
    /// neuron `from` (`coeff = weight · flow`).
    fn accumulate(
        &self,
        disc: &dyn Discretization,
        from: usize,
        units: &[Interneuron],
        out: &mut [f64],
    );

    /// The command vector u_ij of one connection into `out`.
    fn command(
        &self,
        disc: &dyn Discretization,
        from: usize,
        to: usize,
        id: usize,
        out: &mut [f64],
    ) {
        out.fill(0.0);
        let unit = Interneuron {
            from: from as u32,
            to: to as u32,
            connection: id as u32,
            flow: 1.0,
            weight: 1.0,
        };
        self.accumulate(disc, from, &[unit], out);
    }

    /// For a table of connections: how many connection ids it holds (so that a replacement can
    /// be checked against a lattice); `None` for connections computed on demand.
    fn table_ids(&self) -> Option<usize> {
        None
    }
}

/// The control layer's output for one tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControlOutput {
    /// The control vector u (Eq. 16), unscaled.
    pub control: Vec<f64>,
}

/// Sums interneuron outputs through the command connections into the control vector (Eq. 15–16).
pub fn control_vector(
    disc: &dyn Discretization,
    inter: &InterneuronOutputs,
    commands: &dyn CommandConnections,
    out: &mut Vec<f64>,
) {
    out.clear();
    out.resize(commands.controls(), 0.0);
    let units = &inter.units;
    let mut start = 0;
    while start < units.len() {
        let from = units[start].from;
        let mut end = start;
        while end < units.len() && units[end].from == from {
            end += 1;
        }
        commands.accumulate(disc, from as usize, &units[start..end], out);
        start = end;
    }
}

/// Prewired command connections from a known plant (Eq. 14):
/// `u_ij = f(c_i)⁺ (g_ij − g(c_i))`, with f⁺ the minimum-norm right inverse. Computed on demand
/// (one right inverse per blob neuron per tick), so they cost no memory on large lattices.
#[derive(Clone)]
pub struct PrewiredCommands {
    plant: Arc<dyn Plant>,
}

impl std::fmt::Debug for PrewiredCommands {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PrewiredCommands({})", self.plant.describe())
    }
}

impl PrewiredCommands {
    /// Prewired commands for `plant`.
    pub fn new(plant: Arc<dyn Plant>) -> Self {
        PrewiredCommands { plant }
    }
}

impl CommandConnections for PrewiredCommands {
    fn controls(&self) -> usize {
        self.plant.controls()
    }

    fn accumulate(
        &self,
        disc: &dyn Discretization,
        from: usize,
        units: &[Interneuron],
        out: &mut [f64],
    ) {
        let n = disc.dim();
        let ci = disc.centre_vec(from);
        let mut cj = vec![0.0; n];
        let mut g = vec![0.0; n];
        self.plant.drift(&ci, &mut g);
        // Σ coeff (g_ij − g(c_i)), then one right inverse (Eq. 14 is linear in g_ij)
        let mut v = DVector::zeros(n);
        for u in units {
            let c = u.weight * u.flow;
            disc.centre(u.to as usize, &mut cj);
            for k in 0..n {
                v[k] += c * (cj[k] - ci[k] - g[k]);
            }
        }
        let mut f = DMatrix::zeros(n, self.plant.controls());
        self.plant.gain(&ci, &mut f);
        let du = right_inverse(&f) * v;
        for (o, d) in out.iter_mut().zip(du.iter()) {
            *o += d;
        }
    }
}

/// Stored command connections, one m-vector per directed connection id (learned or loaded).
#[derive(Debug, Clone, PartialEq)]
pub struct CommandTable {
    controls: usize,
    /// `u_ij` for connection id c at `c*m .. (c+1)*m`.
    pub values: Vec<f64>,
}

impl CommandTable {
    /// All-zero commands for `ids` connections and `controls` control neurons.
    pub fn zeros(ids: usize, controls: usize) -> Self {
        CommandTable {
            controls,
            values: vec![0.0; ids * controls],
        }
    }

    /// From stored values; checks the shape.
    pub fn from_values(ids: usize, controls: usize, values: Vec<f64>) -> Result<Self, ModelError> {
        if controls == 0 || values.len() != ids * controls {
            return Err(ModelError::WeightsMismatch(format!(
                "{} values for {ids} connections x {controls} controls",
                values.len()
            )));
        }
        super::error::check_finite("command connections", &values)?;
        Ok(CommandTable { controls, values })
    }

    /// Materialises any command source on a discretization (e.g. the prewired commands, to compare).
    pub fn materialize(disc: &dyn Discretization, src: &dyn CommandConnections) -> Self {
        let m = src.controls();
        let mut t = CommandTable::zeros(disc.connection_ids(), m);
        let mut buf = vec![0.0; m];
        for i in 0..disc.len() {
            disc.for_each_connection(i, &mut |j, id| {
                src.command(disc, i, j, id, &mut buf);
                t.values[id * m..(id + 1) * m].copy_from_slice(&buf);
            });
        }
        t
    }

    /// Number of connection ids.
    pub fn ids(&self) -> usize {
        self.values.len() / self.controls
    }

    /// The command vector of connection `id`.
    pub fn get(&self, id: usize) -> &[f64] {
        &self.values[id * self.controls..(id + 1) * self.controls]
    }

    /// Mutable command vector of connection `id`.
    pub fn get_mut(&mut self, id: usize) -> &mut [f64] {
        &mut self.values[id * self.controls..(id + 1) * self.controls]
    }
}

impl CommandConnections for CommandTable {
    fn controls(&self) -> usize {
        self.controls
    }

    fn table_ids(&self) -> Option<usize> {
        Some(self.ids())
    }

    fn accumulate(
        &self,
        _disc: &dyn Discretization,
        _from: usize,
        units: &[Interneuron],
        out: &mut [f64],
    ) {
        for u in units {
            let c = u.weight * u.flow;
            for (o, v) in out.iter_mut().zip(self.get(u.connection as usize)) {
                *o += c * v;
            }
        }
    }
}
