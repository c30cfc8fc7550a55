//! `spinesweep bench admittance`: the servo compliance's A/B bench (`control::experiments::
//! compliance`): a learned impedance profile against the stiff configured gains on a breathing
//! (4 mm, 4 s) and swaying (2 mm rms, 0.05–0.5 Hz) back, the same seed and motion for both arms,
//! over `--seeds` seeds. Prints one JSON object: per arm the medians over seeds of each figure
//! (truth: tangential force on the skin, normal force error, tilt against the moving surface,
//! lateral tracking of the moving crest; and the departure from the commanded line), and the
//! ratios learned / fixed.

use super::{print_json, CliError};
use control::experiments::compliance::{run, BenchOutcome, BenchSetup};
use control::lfd::schedule::GainSchedule;
use control::model::RobotModel;
use serde_json::{json, Map, Value};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct AdmittanceBenchArgs {
    /// Seeds 1..=N (the sway's phases, the sensor's noise).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Length of each stroke, s.
    #[arg(long, default_value_t = 40.0)]
    stroke_s: f64,
    /// A learned impedance profile (from `spinesweep learn`); default: one learned here from the
    /// synthetic demonstrations (`lfd::synth`, seed 3).
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Configuration file (its [controller] and [sim] tables).
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    #[arg(long, default_value = "config/robots/xarm6.urdf")]
    urdf: PathBuf,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

fn schedule(a: &AdmittanceBenchArgs) -> Result<GainSchedule, CliError> {
    match &a.profile {
        Some(p) => crate::cli::learn_cmd::read_profile(p)?
            .schedule()
            .map_err(|e| CliError::Usage(format!("{}: {e}", p.display()))),
        None => {
            let demos =
                control::lfd::synth::synthesize(&control::lfd::synth::SynthConfig::default(), 3);
            control::lfd::learn(&demos, &control::lfd::LearnConfig::default())
                .map(|l| l.schedule)
                .map_err(|e| {
                    CliError::Failed(anyhow::anyhow!("learning the synthetic profile: {e}"))
                })
        }
    }
}

/// `(name, rms, max)` of each figure of one arm.
fn figures(o: &BenchOutcome) -> [(&'static str, f64, f64); 5] {
    [
        (
            "tangential_force_n",
            o.tangential_force_n.rms,
            o.tangential_force_n.max_abs,
        ),
        (
            "force_error_n",
            o.force_error_n.rms,
            o.force_error_n.max_abs,
        ),
        ("tilt_deg", o.tilt_deg.rms, o.tilt_deg.max_abs),
        ("lateral_mm", o.lateral_mm.rms, o.lateral_mm.max_abs),
        (
            "off_reference_mm",
            o.off_reference_mm.rms,
            o.off_reference_mm.max_abs,
        ),
    ]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Per figure, `{"rms": median, "max": median}` over the arm's runs.
fn medians(runs: &[BenchOutcome]) -> Map<String, Value> {
    let mut m = Map::new();
    for i in 0..5 {
        let name = figures(&runs[0])[i].0;
        let rms = median(runs.iter().map(|o| figures(o)[i].1).collect());
        let max = median(runs.iter().map(|o| figures(o)[i].2).collect());
        m.insert(name.into(), json!({"rms": rms, "max": max}));
    }
    m
}

pub fn run_admittance(a: AdmittanceBenchArgs) -> Result<(), CliError> {
    if !(1..=20).contains(&a.seeds) {
        return Err(CliError::Usage(format!(
            "--seeds: {} is outside [1, 20]",
            a.seeds
        )));
    }
    if !(a.stroke_s >= 5.0 && a.stroke_s <= 120.0) {
        return Err(CliError::Usage(format!(
            "--stroke-s: {} is outside [5, 120]",
            a.stroke_s
        )));
    }
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    let config = crate::cli::resolve_config_path(&a.config);
    let (controller, sim, _) = super::sim_cmd::read_config(&config)?;
    let profile = schedule(&a)?;
    let mut arms: [Vec<BenchOutcome>; 2] = [Vec::new(), Vec::new()];
    for seed in 1..=a.seeds {
        for (k, learned) in [false, true].into_iter().enumerate() {
            let mut setup = BenchSetup::new(learned.then(|| profile.clone()), seed);
            // The bench's own contact stiffness estimate stays (as the board run's).
            let stiffness = setup.controller.admittance.stiffness_estimate_n_per_m;
            setup.controller = controller.clone();
            setup.controller.admittance.stiffness_estimate_n_per_m = stiffness;
            setup.sim = sim.clone();
            setup.stroke_s = a.stroke_s;
            let o = run(&model, setup).map_err(|e| CliError::Failed(e.into()))?;
            tracing::info!(
                seed,
                learned,
                completed = o.completed,
                faults = o.faults.len(),
                tangential_rms_n = o.tangential_force_n.rms,
                lateral_rms_mm = o.lateral_mm.rms,
                "admittance bench arm"
            );
            arms[k].push(o);
        }
    }
    let [fixed, learned] = &arms;
    let (mf, ml) = (medians(fixed), medians(learned));
    let mut ratios = Map::new();
    for (name, l) in &ml {
        let f = &mf[name];
        let r =
            |key: &str| l[key].as_f64().unwrap_or(f64::NAN) / f[key].as_f64().unwrap_or(f64::NAN);
        ratios.insert(name.clone(), json!({"rms": r("rms"), "max": r("max")}));
    }
    let clean = |runs: &[BenchOutcome]| runs.iter().all(|o| o.completed && o.faults.is_empty());
    print_json(&json!({
        "bench": "admittance",
        "seeds": a.seeds,
        "stroke_s": a.stroke_s,
        "motion": {
            "breathing_amplitude_mm": 4.0,
            "breathing_period_s": 4.0,
            "sway_rms_mm": 2.0,
            "sway_band_hz": [0.05, 0.5],
            "source": "the bench's own surface motion (to be replaced by the phantom's [motion])",
        },
        "figures_source": "truth: the simulator's contact wrench and probe pose against the moving surface; medians over seeds",
        "fixed": {"gains": "configured [controller.gains] (position control)", "clean": clean(fixed), "figures": mf},
        "learned": {"gains": if a.profile.is_some() { "profile file" } else { "learned from lfd::synth demonstrations" }, "clean": clean(learned), "figures": ml},
        "ratio_learned_over_fixed": ratios,
    }))
}
