//! `fieldmap localize`: the robot side's CLI (the library, `crate::robot`, knows no CLI types).

use super::LocalizeArgs;
use crate::robot::localize::{LocalizeConfig, localize_run};
use crate::robot::ukf::SigmaParams;

/// `fieldmap localize`.
pub(super) fn localize(a: &LocalizeArgs) -> anyhow::Result<()> {
    let cfg = LocalizeConfig {
        ir_updates: a.ir_updates,
        sigma: SigmaParams {
            alpha: a.alpha,
            ..SigmaParams::default()
        },
        ..LocalizeConfig::default()
    };
    let r = localize_run(&a.run, &a.track, &a.out, a.truth.as_deref(), &cfg)?;
    if !a.quiet {
        let s = &r.stats;
        println!(
            "localized {} frames: {} line updates ({} gated), {} mark updates ({} gated), {} IR updates ({} gated); {} scans to {}",
            s.frames,
            s.line_updates,
            s.line_gated,
            s.mark_updates,
            s.mark_gated,
            s.ir_updates,
            s.ir_gated,
            r.scans,
            a.out.join("scans.fmlog").display()
        );
        if let (Some(d), Some(f), Some(m)) = (r.dead_reckoning, r.filter, r.smoother) {
            println!(
                "pose RMSE against the truth: dead reckoning {:.4} m / {:.4} rad, UKF {:.4} m / {:.4} rad, URTS {:.4} m / {:.4} rad",
                d.position_rmse,
                d.heading_rmse,
                f.position_rmse,
                f.heading_rmse,
                m.position_rmse,
                m.heading_rmse
            );
        }
        println!("mean smoothed position σ {:.4} m", r.smoother_mean_sigma);
    }
    Ok(())
}
