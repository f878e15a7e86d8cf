//! What stands for a run in a report: its final evaluation, or the mean of its last n
//! evaluations during training.

use std::collections::BTreeMap;
use std::path::Path;

use cobimo_store::Store;

use super::grouped::curve;
use crate::stats::mean_std;
use crate::sweep::RunResult;

/// What stands for a run in the report's tables and statistics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scored {
    /// Its final evaluation (the results' `score`), as the paper reports.
    Final,
    /// The mean of its last n evaluations during training (`eval_score` in its learner's
    /// metrics), as OfflineRL-Kit reports its last 10: steadier than one evaluation
    /// where the learning curve swings.
    LastEvaluations(usize),
}

impl Scored {
    /// The tables' title.
    pub(super) fn title(self) -> String {
        match self {
            Scored::Final => "Final score".into(),
            Scored::LastEvaluations(n) => format!("Mean of the last {n} evaluations"),
        }
    }

    /// The same within a sentence.
    pub(super) fn noun(self) -> String {
        match self {
            Scored::Final => "final score".into(),
            Scored::LastEvaluations(n) => format!("mean of the last {n} evaluations"),
        }
    }

    /// The score of each of `runs` that has one, by run id, their metrics read from the
    /// store else from the results folder `dir`; an error naming the first run that logged
    /// fewer than n evaluations.
    pub(super) fn of(
        self,
        store: &Store,
        dir: &Path,
        runs: &[&RunResult],
    ) -> anyhow::Result<BTreeMap<String, f64>> {
        let mut out = BTreeMap::new();
        for r in runs {
            let score = match self {
                Scored::Final => r.score,
                Scored::LastEvaluations(n) => {
                    let mut evals = curve(store, dir, r, "eval_score")?;
                    evals.sort_by_key(|(step, _)| *step);
                    if evals.len() < n {
                        anyhow::bail!(
                            "--last {n}: run {} logged {} evaluations during training \
                             (fewer than {n}; see its learner.eval_every)",
                            r.run_id,
                            evals.len()
                        );
                    }
                    let last: Vec<f64> = evals[evals.len() - n..].iter().map(|p| p.1).collect();
                    Some(mean_std(&last).0)
                }
            };
            if let Some(s) = score {
                out.insert(r.run_id.clone(), s);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::RunStatus;

    /// The last n evaluations by step, whatever the order of the lines; a run with fewer
    /// is an error naming it.
    #[test]
    fn a_run_scores_by_its_final_evaluation_or_its_last_n() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().join("store")).unwrap();
        let r = RunResult {
            status: RunStatus::Ok,
            score: Some(7.0),
            ..RunResult::not_yet_run("r0".into(), BTreeMap::new(), 0)
        };
        let folder = dir.path().join("runs").join("r0");
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::write(
            folder.join(crate::runs::METRICS_FILE),
            "{\"step\": 30, \"eval_score\": 6.0}\n{\"step\": 10, \"eval_score\": 100.0}\n\
             {\"step\": 20, \"eval_score\": 2.0}\n{\"step\": 25, \"loss\": 50.0}\n",
        )
        .unwrap();
        let score = |s: Scored| s.of(&store, dir.path(), &[&r]);
        assert_eq!(score(Scored::Final).unwrap()["r0"], 7.0);
        assert_eq!(score(Scored::LastEvaluations(2)).unwrap()["r0"], 4.0);
        assert_eq!(score(Scored::LastEvaluations(3)).unwrap()["r0"], 36.0);
        let e = score(Scored::LastEvaluations(4)).unwrap_err().to_string();
        assert_eq!(
            e,
            "--last 4: run r0 logged 3 evaluations during training (fewer than 4; see its \
             learner.eval_every)"
        );
    }
}
