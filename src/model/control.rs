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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;
    use crate::model::plant::{f0, RotationPlant};

    /// f0 with a constant drift: Eq. 14 must take the drift out.
    struct Drifting;
    impl Plant for Drifting {
        fn dim(&self) -> usize {
            2
        }
        fn controls(&self) -> usize {
            4
        }
        fn drift(&self, _q: &[f64], out: &mut [f64]) {
            out.copy_from_slice(&[0.5, -0.25]);
        }
        fn gain(&self, _q: &[f64], out: &mut DMatrix<f64>) {
            out.copy_from(&f0());
        }
        fn describe(&self) -> String {
            "drifting f0".into()
        }
    }

    fn lattice() -> Lattice {
        Lattice::new(&[0.0, 0.0], &[3.0, 3.0], &[3, 3], true).unwrap()
    }

    fn unit(l: &Lattice, i: usize, j: usize, weight: f64, flow: f64) -> Interneuron {
        let mut id = None;
        l.for_each_connection(i, &mut |k, c| {
            if k == j {
                id = Some(c);
            }
        });
        Interneuron {
            from: i as u32,
            to: j as u32,
            connection: id.expect("neighbours") as u32,
            flow,
            weight,
        }
    }

    #[test]
    fn prewired_commands_satisfy_eq_14_with_the_minimum_norm() {
        let l = lattice();
        let cmds = PrewiredCommands::new(Arc::new(Drifting));
        let mut u = vec![0.0; 4];
        let mut checked = 0;
        for i in 0..l.len() {
            let ci = l.centre_vec(i);
            l.for_each_connection(i, &mut |j, id| {
                let cj = l.centre_vec(j);
                cmds.command(&l, i, j, id, &mut u);
                // g(c_i) + f0 u = c_j − c_i
                let v = [0.5 + u[0] - u[2], -0.25 + u[1] - u[3]];
                assert!((v[0] - (cj[0] - ci[0])).abs() < 1e-12, "{v:?}");
                assert!((v[1] - (cj[1] - ci[1])).abs() < 1e-12, "{v:?}");
                // no component along f0's null space (1, 1, 1, 1) nor (1, 0, 1, 0) − (0, 1, 0, 1)
                assert!(
                    (u[0] + u[2]).abs() < 1e-12 && (u[1] + u[3]).abs() < 1e-12,
                    "{u:?}"
                );
                checked += 1;
            });
        }
        // 3×3 with diagonals: 6 + 6 + 8 undirected connections
        assert_eq!(checked, 40);
    }

    #[test]
    fn the_control_layer_sums_interneuron_outputs_through_each_neurons_commands() {
        // the rotation plant's gain differs from neuron to neuron, so each run of units must be
        // inverted at its own neuron
        let l = lattice();
        let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(1.0).unwrap());
        let cmds = PrewiredCommands::new(plant);
        let units = vec![
            unit(&l, 4, 5, 0.5, 2.0),
            unit(&l, 4, 8, 0.5, -0.5),
            unit(&l, 0, 1, 0.25, 1.0),
            unit(&l, 0, 3, 0.25, 3.0),
        ];
        let inter = InterneuronOutputs {
            units: units.clone(),
            ..InterneuronOutputs::default()
        };
        let mut got = Vec::new();
        control_vector(&l, &inter, &cmds, &mut got);
        let mut want = [0.0; 4];
        let mut u = vec![0.0; 4];
        for x in &units {
            cmds.command(
                &l,
                x.from as usize,
                x.to as usize,
                x.connection as usize,
                &mut u,
            );
            for k in 0..4 {
                want[k] += x.weight * x.flow * u[k];
            }
        }
        for k in 0..4 {
            assert!((got[k] - want[k]).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        // a table holding the same commands gives the same control
        let table = CommandTable::materialize(&l, &cmds);
        let mut from_table = Vec::new();
        control_vector(&l, &inter, &table, &mut from_table);
        for k in 0..4 {
            assert!((from_table[k] - want[k]).abs() < 1e-12);
        }
        // no interneuron output, no control
        control_vector(&l, &InterneuronOutputs::default(), &table, &mut got);
        assert_eq!(got, vec![0.0; 4]);
    }

    #[test]
    fn a_command_table_checks_its_shape_and_values() {
        assert!(CommandTable::from_values(3, 2, vec![0.0; 5]).is_err());
        assert!(CommandTable::from_values(3, 0, vec![]).is_err());
        assert!(CommandTable::from_values(1, 2, vec![1.0, f64::NAN]).is_err());
        let mut t = CommandTable::from_values(3, 2, (0..6).map(f64::from).collect()).unwrap();
        assert_eq!((t.ids(), t.controls(), t.table_ids()), (3, 2, Some(3)));
        assert_eq!(t.get(1), &[2.0, 3.0]);
        t.get_mut(2)[0] = -1.0;
        assert_eq!(t.get(2), &[-1.0, 5.0]);
        assert_eq!(CommandTable::zeros(4, 3).values, vec![0.0; 12]);
        // commands computed on demand hold no table to check against a lattice
        let prewired = PrewiredCommands::new(Arc::new(Drifting));
        assert_eq!((prewired.table_ids(), prewired.controls()), (None, 4));
        assert_eq!(format!("{prewired:?}"), "PrewiredCommands(drifting f0)");
    }
}
