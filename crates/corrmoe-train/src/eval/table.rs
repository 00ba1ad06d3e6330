//! The terminal table `corrmoe-launch eval` prints.

use corrmoe_geometry::MetricsSummary;

use super::{BASELINE, Evaluation, PathMetrics, ransac_threshold_label};

impl Evaluation {
    /// A readable table: overall and per scene, AUC@5/10/20, mAP@5/10/20, P, R, F (harmonic
    /// mean of mean P and mean R) and F(pair) (mean per-pair F), for each pose path run.
    pub fn to_table(&self) -> String {
        let mut out = String::new();
        out.push_str(&format!("method  {}\n", or_dash(&self.method)));
        out.push_str(&format!(
            "data    {} ({} pairs)\n",
            or_dash(&self.data),
            self.direct.overall.pairs
        ));
        if self.ransac.is_some() || self.method == BASELINE {
            out.push_str(&format!(
                "RANSAC  threshold {} (eval.ransac_protocol = \"{}\")\n",
                ransac_threshold_label(&self.eval),
                self.eval.ransac_protocol
            ));
        }
        let width = self
            .direct
            .scenes
            .iter()
            .map(|s| s.scene.chars().count() + 2)
            .max()
            .unwrap_or(0)
            .max("overall".len());
        let mut section = |title: String, m: &PathMetrics| {
            out.push('\n');
            out.push_str(&title);
            out.push('\n');
            let [t0, t1, t2] = self.thresholds_deg;
            out.push_str(&format!(
                "{:<width$} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}\n",
                "scene",
                "pairs",
                format!("AUC@{t0}"),
                format!("AUC@{t1}"),
                format!("AUC@{t2}"),
                format!("mAP@{t0}"),
                format!("mAP@{t1}"),
                format!("mAP@{t2}"),
                "P",
                "R",
                "F",
                "F(pair)",
            ));
            let mut row = |name: String, s: &MetricsSummary| {
                let opt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
                out.push_str(&format!(
                    "{name:<width$} {:>6} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7} {:>7} {:>7} {:>7}\n",
                    s.pairs,
                    s.auc[0],
                    s.auc[1],
                    s.auc[2],
                    s.map[0],
                    s.map[1],
                    s.map[2],
                    opt(s.precision),
                    opt(s.recall),
                    opt(s.f1),
                    opt(s.f1_mean),
                ));
            };
            row("overall".into(), &m.overall);
            for s in &m.scenes {
                row(format!("  {}", s.scene), &s.metrics);
            }
        };
        section(
            format!(
                "pose: direct ({}; recover_pose on y_hat < {:e}, no RANSAC after it)",
                or_dash(&self.direct_estimator),
                self.eval.pose_threshold
            ),
            &self.direct,
        );
        if let Some(r) = &self.ransac {
            section(
                format!(
                    "pose: RANSAC on y_hat < {:e}, {} (threshold {}, confidence {}, at most {} \
                     iterations)",
                    self.eval.pose_threshold,
                    match self.eval.ransac_guided {
                        true => "guided by the method's weights where it gives them",
                        false => "unguided (eval.ransac_guided = false)",
                    },
                    ransac_threshold_label(&self.eval),
                    self.eval.ransac_confidence,
                    self.eval.ransac_max_iters
                ),
                r,
            );
        }
        if let Some(runs) = &self.seed_runs {
            let [t0, t1, t2] = self.thresholds_deg;
            let auc = |a: &[f64; 3]| format!("{:>7.2} {:>7.2} {:>7.2}", a[0], a[1], a[2]);
            out.push_str(&format!(
                "\npose: {}, AUC under {} seeds of the robust estimator (above: seed {})\n",
                runs.path,
                runs.seeds.len(),
                runs.seeds[0]
            ));
            let (a0, a1, a2) = (
                format!("AUC@{t0}"),
                format!("AUC@{t1}"),
                format!("AUC@{t2}"),
            );
            out.push_str(&format!("{:<7} {a0:>7} {a1:>7} {a2:>7}\n", "seed"));
            for (seed, a) in runs.seeds.iter().zip(&runs.auc) {
                out.push_str(&format!("{seed:<7} {}\n", auc(a)));
            }
            for (name, a) in [("mean", &runs.mean), ("min", &runs.min), ("max", &runs.max)] {
                out.push_str(&format!("{name:<7} {}\n", auc(a)));
            }
        }
        out.push_str(&format!(
            "\nAUC: true AUC (percent); mAP: OANet histogram; P/R/F on all correspondences, y_hat < {:e}\n",
            self.eval.inlier_threshold
        ));
        out
    }
}

fn or_dash(s: &str) -> &str {
    if s.is_empty() { "-" } else { s }
}
