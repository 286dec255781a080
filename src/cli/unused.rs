//! Flags a run accepts (the verbs share one set of evidence flags) but would not use: given on the
//! command line, or in a job's `map` arguments, they are an error rather than silently ignored —
//! `map static --method ogm --omega 1.5` would otherwise look like it did something.
//!
//! Ids as clap derives them (field names); only values from the command line count, so defaults
//! never trip it.

use clap::ArgMatches;
use clap::parser::ValueSource;

use crate::methods::dynamic::DynamicMethod;
use crate::methods::static_map::StaticMethod;
use crate::solver::SolverKind;

/// The static methods' observation model (mrf-filter, mrf-predict, grf).
const MODEL: &[&str] = &[
    "evidence",
    "fit",
    "reg_sigma",
    "false_hit",
    "missed_hit",
    "sigma2",
    "noise",
    "mu0",
];
/// The MRF prior and its linear solver (mrf-filter, mrf-predict).
const MRF: &[&str] = &[
    "j",
    "order",
    "lambda",
    "solver",
    "omega",
    "tol",
    "max_iters",
];
/// The static grf's own flags.
const GRF: &[&str] = &[
    "kernel",
    "ell",
    "sf2",
    "query_resolution",
    "grf_tile",
    "grf_margin",
    "grf_solver",
];
/// The GRF flags hmm-grf reads (`HmmGrfConfig::from_grf`).
const HMM_GRF: &[&str] = &["kernel", "ell", "sf2", "grf_tile", "grf_margin"];

/// The flags of `m` (a `map static` or `map dynamic` command line) that its method does not use,
/// as a message naming them; `None` when every flag given is used.
pub(super) fn unused_flags(verb: &str, m: &ArgMatches) -> Option<String> {
    let (unused, why): (Vec<&str>, String) = match verb {
        "static" => {
            let method = m
                .get_one::<StaticMethod>("method")
                .copied()
                .unwrap_or(StaticMethod::Ogm);
            match method {
                StaticMethod::Ogm => (
                    [MODEL, MRF, GRF].concat(),
                    "ogm has no observation model, prior or solver".into(),
                ),
                StaticMethod::MrfFilter | StaticMethod::MrfPredict => {
                    let mut u = GRF.to_vec();
                    if m.get_one::<SolverKind>("solver") != Some(&SolverKind::Sor) {
                        u.push("omega"); // SOR's relaxation factor only
                    }
                    (u, "they set grf, or SOR's relaxation (--solver sor)".into())
                }
                StaticMethod::Grf => (MRF.to_vec(), "they set the MRF prior and solver".into()),
            }
        }
        "dynamic" => {
            let method = m
                .get_one::<DynamicMethod>("method")
                .copied()
                .unwrap_or(DynamicMethod::Hmm);
            let mut u = [MODEL, MRF, &["holdout"]].concat();
            if method == DynamicMethod::HmmGrf {
                // --query-resolution has its own error (hmm-grf predicts at the evidence's).
                u.extend(
                    GRF.iter()
                        .filter(|id| !HMM_GRF.contains(id) && **id != "query_resolution"),
                );
            } else {
                u.extend(GRF);
            }
            if method != DynamicMethod::HmmMrf {
                u.extend(["prior_beta", "prior_space"]);
            }
            if method != DynamicMethod::HmmGrf {
                u.push("prior_mean");
            }
            (
                u,
                "they set the static methods' model, prior and solver, another dynamic \
                 method's prior, or held-out scans"
                    .into(),
            )
        }
        _ => return None,
    };
    let given: Vec<String> = unused
        .iter()
        .filter(|id| m.value_source(id) == Some(ValueSource::CommandLine))
        .map(|id| format!("--{}", id.replace('_', "-")))
        .collect();
    let method = m
        .get_raw("method")
        .and_then(|mut v| v.next())
        .map_or_else(String::new, |v| {
            format!(" --method {}", v.to_string_lossy())
        });
    (!given.is_empty()).then(|| {
        format!(
            "map {verb}{method} does not use {} ({why}): leave them out",
            given.join(", ")
        )
    })
}
