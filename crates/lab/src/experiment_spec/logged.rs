//! `report.logged = "saturation"` (spec 5.2's DDPG failure): every run's logged iterations (the policy's action
//! saturation on the sampled batches' states, the mean Q, the actor's gradient norm) into `metrics.csv`, their IQM
//! curves per task (`saturation_<task>`, `q_mean_<task>`, `actor_grad_norm_<task>`) and the README's table of each
//! cell at the end of its runs, with the step each seed **diverged** at: the first logged step from which its
//! saturation stays >= [`DIVERGED`] to the end (the definition fixed before the runs). A seed carried from the
//! committed results needs its iterations in the committed `metrics.csv`.
use anyhow::{Context, Result};
use bsp_results::seeds::csv_rows;
use bsp_results::{Curve, Entry, plot};
use std::path::Path;

/// Saturation at or above this, to the end of the run, is divergence.
const DIVERGED: f64 = 0.9;

/// The committed iterations' file.
pub(super) const METRICS_CSV: &str = "metrics.csv";

/// One logged iteration of a run's metrics.jsonl.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Logged {
    pub step: usize,
    pub saturation: f64,
    pub q_mean: f64,
    pub grad_norm: f64,
}

/// A run directory's logged iterations.
pub(super) fn read_logged(dir: &Path) -> Result<Vec<Logged>> {
    let p = dir.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let mut out = Vec::new();
    for l in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(l).with_context(|| format!("corrupt line in {}", p.display()))?;
        let f = |k: &str| -> Result<f64> {
            v[k].as_f64()
                .with_context(|| format!("{}: a line without {k}", p.display()))
        };
        out.push(Logged {
            step: f("step")? as usize,
            saturation: f("action_saturation")?,
            q_mean: f("q_mean")?,
            grad_norm: f("actor_grad_norm")?,
        });
    }
    Ok(out)
}

/// The iterations of seed `seed` of `task`/`variant` an earlier sitting committed in `metrics.csv` under `old`
/// (empty when there are none).
pub(super) fn committed_logged(old: &Path, task: &str, variant: &str, seed: u64) -> Vec<Logged> {
    csv_rows(&old.join(METRICS_CSV), |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 7, "malformed metrics.csv line {l:?}");
        Ok((
            (f[0].to_string(), f[1].to_string(), f[2].parse::<u64>()?),
            Logged {
                step: f[3].parse()?,
                saturation: f[4].parse()?,
                q_mean: f[5].parse()?,
                grad_norm: f[6].parse()?,
            },
        ))
    })
    .unwrap_or_default()
    .into_iter()
    .filter(|(k, _)| k.0 == task && k.1 == variant && k.2 == seed)
    .map(|(_, l)| l)
    .collect()
}

/// The first logged step from which saturation stays >= [`DIVERGED`] to the last logged iteration (None: it does
/// not). Iterations before learning starts (no gradient step: saturation 0) count as below.
pub(super) fn diverged_at(log: &[Logged]) -> Option<usize> {
    let mut at = None;
    for l in log {
        if l.saturation >= DIVERGED {
            at.get_or_insert(l.step);
        } else {
            at = None;
        }
    }
    at
}

/// IQM curves of one metric over seeds, at the steps every seed logged.
fn metric_entries(
    task: &str,
    variant: &str,
    logs: &[Vec<Logged>],
    f: fn(&Logged) -> f64,
) -> Vec<Entry> {
    let points: Vec<Vec<(usize, f64)>> = logs
        .iter()
        .map(|log| log.iter().map(|l| (l.step, f(l))).collect())
        .collect();
    bsp_results::seeds::common_step_entries(task, variant, &points)
}

/// What the collect gathers: `metrics.csv`'s lines and the README's table.
pub(super) struct LoggedTable {
    csv: String,
    table: String,
}

impl LoggedTable {
    pub fn new() -> Self {
        Self {
            csv: String::from("task,variant,seed,step,action_saturation,q_mean,actor_grad_norm\n"),
            table: String::from(
                "| task | variant | seeds | eval return at the end, IQM [95% CI] | saturation at the end | diverged \
                 (saturation >= 0.9 to the end), per seed | Q scale at the end | actor gradient norm at the end |\n\
                 |---|---|---:|---|---|---|---|---|\n",
            ),
        }
    }

    /// A seed's iterations into `metrics.csv`.
    pub fn seed(&mut self, task: &str, variant: &str, seed: u64, log: &[Logged]) {
        for l in log {
            self.csv.push_str(&format!(
                "{task},{variant},{seed},{},{:.4},{:.4},{:.5}\n",
                l.step, l.saturation, l.q_mean, l.grad_norm
            ));
        }
    }

    /// A cell's row from its seeds' iterations and eval entries; returns its (saturation, Q, gradient) curves.
    pub fn cell(
        &mut self,
        task: &str,
        variant: &str,
        logs: &[Vec<Logged>],
        evals: &[Entry],
    ) -> [Curve; 3] {
        let sat = metric_entries(task, variant, logs, |l| l.saturation);
        let q = metric_entries(task, variant, logs, |l| l.q_mean);
        let g = metric_entries(task, variant, logs, |l| l.grad_norm);
        let last = |e: &[Entry]| {
            e.last().map_or("-".to_string(), |x| {
                format!("{:.3} [{:.3}, {:.3}]", x.iqm, x.ci95[0], x.ci95[1])
            })
        };
        let divs: Vec<String> = logs
            .iter()
            .map(|l| diverged_at(l).map_or("no".to_string(), |s| format!("at {s}")))
            .collect();
        self.table.push_str(&format!(
            "| {task} | {variant} | {} | {} | {} | {} | {} | {} |\n",
            logs.len(),
            evals.last().map_or("-".to_string(), |x| format!(
                "{:.1} [{:.1}, {:.1}]",
                x.iqm, x.ci95[0], x.ci95[1]
            )),
            last(&sat),
            divs.join(", "),
            last(&q),
            last(&g),
        ));
        let curve = |e: &[Entry]| Curve::from_entries(variant, &e.iter().collect::<Vec<_>>(), true);
        [curve(&sat), curve(&q), curve(&g)]
    }

    /// One task's three plots of its cells' curves (saturation, Q, gradient per cell).
    pub fn plots(out: &Path, task: &str, curves: Vec<[Curve; 3]>) -> Result<()> {
        let mut by_metric: [Vec<Curve>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for c in curves {
            for (k, x) in c.into_iter().enumerate() {
                by_metric[k].push(x);
            }
        }
        for ((stem, title, y), curves) in [
            (
                "saturation",
                "action saturation (share of |a| >= 0.99)",
                "saturation",
            ),
            ("q_mean", "Q scale (mean Q on the batch)", "Q"),
            ("actor_grad_norm", "actor gradient norm", "gradient norm"),
        ]
        .into_iter()
        .zip(by_metric)
        {
            plot(
                &out.join(format!("{stem}_{task}")),
                &format!("{task}: {title} (IQM, 95% CI)"),
                y,
                &curves,
            )?;
        }
        Ok(())
    }

    /// Writes `metrics.csv`; returns the README's table.
    pub fn finish(self, out: &Path) -> Result<String> {
        std::fs::write(out.join(METRICS_CSV), self.csv)?;
        Ok(self.table)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log(sats: &[f64]) -> Vec<Logged> {
        sats.iter()
            .enumerate()
            .map(|(i, &s)| Logged {
                step: 1000 * (i + 1),
                saturation: s,
                q_mean: 0.0,
                grad_norm: 0.0,
            })
            .collect()
    }

    #[test]
    fn divergence_is_saturation_that_stays_to_the_end() {
        assert_eq!(diverged_at(&log(&[])), None);
        assert_eq!(diverged_at(&log(&[0.0, 0.2, 0.5])), None);
        assert_eq!(diverged_at(&log(&[0.0, 0.95, 0.99, 1.0])), Some(2000));
        // A spell at the bounds that recovers is not divergence; the last one that lasts is.
        assert_eq!(diverged_at(&log(&[0.95, 0.2, 0.9, 0.91])), Some(3000));
        assert_eq!(diverged_at(&log(&[0.95, 0.96, 0.5])), None);
    }
}
