//! Presets: the paper's model as printed, or the engineered defaults.
//!
//! | | `paper` | `engineered` (the default) |
//! |---|---|---|
//! | wall guard and its withdrawal ([`super::interneuron::Guard`]) | off | on |
//! | clearance from obstacles when a world leaves it unset | 0 | half a spacing |
//! | field of every world (boxes, balls, occupancy grids, none) | the dipole `I = s/s − t/t` (Sec. 3.1) | the descent field |
//! | coverage of obstacles by the lattice | prudent: a touched cell is silent | connected: a partly covered cell is silent only where a step would cut an obstacle |
//! | learning rule | [`Rule::Hebbian`], Robbins–Monro per interneuron | [`Rule::Regression`] |
//!
//! Where the paper is silent both presets make the same documented choices: signed interneuron
//! flows (READING-NOTES question 1), no per-neuron normalisation (the footnote to Eq. 15 says it
//! works equally well without), the tracked speed of [`super::closed_loop`] (question 4) and the
//! commands' length (see [`super::learning`]). Explicit settings win over a preset.

use super::closed_loop::{ControllerConfig, FieldMode};
use super::error::ModelError;
use super::learning::{LearnConfig, Rule, Schedule};

/// A named set of defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Today's defaults: wall guard, obstacle margin, the descent field, regression.
    #[default]
    Engineered,
    /// The paper where it is explicit: no guard or withdrawal, no margin, the dipole field,
    /// Sec. 3.4's Hebbian rule.
    Paper,
}

/// Preset names, as the CLI and the service spell them.
pub const PRESET_NAMES: [&str; 2] = ["engineered", "paper"];

impl Preset {
    /// The preset called `name` (`""` is `engineered`).
    pub fn from_name(name: &str) -> Result<Preset, ModelError> {
        match name {
            "" | "engineered" => Ok(Preset::Engineered),
            "paper" => Ok(Preset::Paper),
            other => Err(ModelError::invalid(
                "preset",
                format!("{other:?} (\"engineered\" or \"paper\")"),
            )),
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Engineered => "engineered",
            Preset::Paper => "paper",
        }
    }

    /// Whether the wall guard (and its withdrawal reflexes) is on.
    pub fn wall_guard(self) -> bool {
        self == Preset::Engineered
    }

    /// The clearance a world gets when it leaves it unset (`None` = half a spacing).
    pub fn default_clearance(self) -> Option<f64> {
        match self {
            Preset::Engineered => None,
            Preset::Paper => Some(0.0),
        }
    }

    /// The field a session follows when it asks for none, whatever its world: the descent field
    /// (which reaches every target of the start's component, and brings the lattice coverage
    /// that keeps narrow passages open) or the paper's dipole.
    pub fn default_field(self) -> FieldMode {
        match self {
            Preset::Engineered => FieldMode::Descent,
            Preset::Paper => FieldMode::Dipole,
        }
    }

    /// The learning rule when none is asked for.
    pub fn rule(self) -> Rule {
        match self {
            Preset::Engineered => Rule::Regression,
            Preset::Paper => Rule::Hebbian,
        }
    }

    /// The controller's settings of this preset (its default field).
    pub fn controller_config(self) -> ControllerConfig {
        ControllerConfig {
            wall_guard: self.wall_guard(),
            clearance: self.default_clearance(),
            field: self.default_field(),
            ..ControllerConfig::default()
        }
    }

    /// Babbling settings of this preset (Robbins–Monro, the exact average, for both).
    pub fn learn_config(self, seed: u64) -> LearnConfig {
        LearnConfig {
            rule: self.rule(),
            schedule: Schedule::RobbinsMonro { n0: 0.0 },
            seed,
            ..LearnConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for name in PRESET_NAMES {
            assert_eq!(Preset::from_name(name).unwrap().name(), name);
        }
        assert_eq!(Preset::from_name("").unwrap(), Preset::Engineered);
        let err = Preset::from_name("Paper").unwrap_err().to_string();
        assert!(err.contains("preset"), "{err}");
    }

    #[test]
    fn the_paper_preset_turns_the_modifications_off() {
        let paper = Preset::Paper.controller_config();
        assert!(!paper.wall_guard);
        assert_eq!(paper.clearance, Some(0.0));
        assert_eq!(paper.field, FieldMode::Dipole);
        assert_eq!(Preset::Paper.learn_config(3).rule, Rule::Hebbian);
        let eng = Preset::Engineered.controller_config();
        assert!(eng.wall_guard);
        assert_eq!(eng.clearance, None);
        assert_eq!(eng.field, FieldMode::Descent);
        assert_eq!(
            eng,
            ControllerConfig {
                field: FieldMode::Descent,
                ..ControllerConfig::default()
            }
        );
        assert_eq!(Preset::Engineered.learn_config(1), LearnConfig::default());
    }
}
