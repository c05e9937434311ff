//! `neuropilot learn`: babbling against a model plant into a weights file.

use super::PlantArg;
use anyhow::{Context, Result};
use neuropilot::apps::learn::{learn_to_file, LearnOptions, PlantChoice};
use neuropilot::model::learning::{LearnConfig, Rule, Schedule};
use std::path::PathBuf;

/// Learning rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RuleArg {
    /// Activity-gated regression of the control on the observed movement.
    Regression,
    /// Activity-gated running average with scale normalisation.
    Gated,
    /// Sec. 3.4's Hebbian rule, Δu_ij = α_ij (s_i I_ij u − u_ij), a rate per interneuron.
    Hebbian,
    /// The rule as printed with one global rate, every interneuron updated.
    Printed,
}

/// Learning-rate schedules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScheduleArg {
    /// The exact running average (with a prior weight n0).
    RobbinsMonro,
    /// A constant rate alpha.
    Constant,
}

/// Arguments of `neuropilot learn`.
#[derive(clap::Args)]
pub struct Args {
    /// The plant.
    #[arg(long, value_enum)]
    plant: PlantArg,
    /// alpha_max of the rotation plant.
    #[arg(long, default_value_t = std::f64::consts::FRAC_PI_2)]
    alpha_max: f64,
    /// Neurons per axis, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "20,20")]
    cells: Vec<usize>,
    /// Lower corner of the box (default all 0).
    #[arg(long, value_delimiter = ',')]
    lower: Option<Vec<f64>>,
    /// Upper corner of the box (default all 1).
    #[arg(long, value_delimiter = ',')]
    upper: Option<Vec<f64>>,
    /// Diagonal neighbours.
    #[arg(long)]
    diagonal: bool,
    /// Receptive-field width in lattice spacings.
    #[arg(long, default_value_t = neuropilot::model::coding::DEFAULT_WIDTH)]
    width: f64,
    /// Receptive-field cutoff in widths.
    #[arg(long, default_value_t = neuropilot::model::coding::DEFAULT_CUTOFF)]
    cutoff: f64,
    /// Babbling samples.
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    /// Output weights file (.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The learning rule.
    #[arg(long, value_enum, default_value_t = RuleArg::Regression)]
    rule: RuleArg,
    /// The rate schedule.
    #[arg(long, value_enum, default_value_t = ScheduleArg::RobbinsMonro)]
    schedule: ScheduleArg,
    /// Rate of the constant schedule.
    #[arg(long, default_value_t = 0.02)]
    alpha: f64,
    /// Prior weight of the Robbins-Monro schedule.
    #[arg(long, default_value_t = 0.0)]
    n0: f64,
    /// Save atomically every this many samples as well (0 = only at the end).
    #[arg(long, default_value_t = 0)]
    checkpoint_every: usize,
    /// Testing aid: abort the process after writing the final temporary file, before the rename.
    #[arg(long, hide = true)]
    abort_before_commit: bool,
}

/// Babbles into the weights file and prints the summary.
pub fn run(a: Args) -> Result<()> {
    let n = a.cells.len();
    let coder = neuropilot::model::coding::CoarseCoder::new(a.width, a.cutoff)?;
    let opts = LearnOptions {
        plant: match a.plant {
            PlantArg::Linear => PlantChoice::Linear,
            PlantArg::Rotation => PlantChoice::Rotation {
                alpha_max: a.alpha_max,
            },
        },
        lattice: neuropilot::formats::weights::LatticeSpec {
            lower: a.lower.unwrap_or_else(|| vec![0.0; n]),
            upper: a.upper.unwrap_or_else(|| vec![1.0; n]),
            cells: a.cells,
            diagonal: a.diagonal,
        },
        coder,
        samples: a.samples,
        learn: LearnConfig {
            rule: match a.rule {
                RuleArg::Regression => Rule::Regression,
                RuleArg::Gated => Rule::Gated,
                RuleArg::Hebbian => Rule::Hebbian,
                RuleArg::Printed => Rule::Printed,
            },
            schedule: match a.schedule {
                ScheduleArg::RobbinsMonro => Schedule::RobbinsMonro { n0: a.n0 },
                ScheduleArg::Constant => Schedule::Constant { alpha: a.alpha },
            },
            seed: a.seed,
            ..Default::default()
        },
        out: a.out.clone(),
        checkpoint_every: a.checkpoint_every,
        abort_before_commit: a.abort_before_commit,
    };
    let bar = indicatif::ProgressBar::new(a.samples as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "babbling [{bar:40}] {pos}/{len} samples ({per_sec}, {eta})",
        )?
        .progress_chars("=> "),
    );
    let summary = learn_to_file(&opts, &mut |k| bar.set_position(k as u64))
        .with_context(|| format!("learning into {}", a.out.display()))?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
