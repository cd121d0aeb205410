//! The gate's classifier: an L2-regularised logistic regression over the match evidence, giving
//! the probability that a match is right.
//!
//! Fitted by iteratively reweighted least squares; each step is a weighted least-squares problem
//! over every labelled example (thousands of rows), solved by a QR decomposition with faer.
//! Features are standardised with the training data's mean and spread, kept in the model, so the
//! weights in the calibration file are comparable with each other (a weight is the change of the
//! log-odds per standard deviation of its feature).

use faer::Mat;
use faer::linalg::solvers::SolveLstsq;
use serde::{Deserialize, Serialize};

/// A fitted logistic model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Logistic {
    /// Feature names, in order.
    pub features: Vec<String>,
    /// Mean of each feature over the training data.
    pub mean: Vec<f64>,
    /// Spread (standard deviation, at least a small floor) of each feature.
    pub scale: Vec<f64>,
    /// Weight of each standardised feature (log-odds per standard deviation).
    pub weights: Vec<f64>,
    /// Intercept (log-odds at the mean of every feature).
    pub bias: f64,
}

/// Errors fitting a classifier.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ClassifierFitError {
    /// Rows of different lengths, or names that do not match them.
    #[error("{0}")]
    Shape(String),
    /// Both classes are needed.
    #[error("the examples need both right and wrong matches ({right} right, {wrong} wrong)")]
    OneClass {
        /// Right matches.
        right: usize,
        /// Wrong matches.
        wrong: usize,
    },
    /// A feature value is not finite.
    #[error("feature '{feature}' of example {row} is not finite ({value})")]
    NotFinite {
        /// Feature.
        feature: String,
        /// Example index.
        row: usize,
        /// Value.
        value: f64,
    },
}

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

impl Logistic {
    /// Fits `y = P(right | x)` to the examples (`x[i]` has one value per name in `features`).
    /// `l2` is the penalty on the standardised weights (not the bias).
    pub fn fit(
        features: &[&str],
        x: &[Vec<f64>],
        y: &[bool],
        l2: f64,
    ) -> Result<Logistic, ClassifierFitError> {
        let p = features.len();
        if x.len() != y.len() {
            return Err(ClassifierFitError::Shape(format!(
                "{} examples but {} labels",
                x.len(),
                y.len()
            )));
        }
        for (i, r) in x.iter().enumerate() {
            if r.len() != p {
                return Err(ClassifierFitError::Shape(format!(
                    "example {i} has {} values for {p} features",
                    r.len()
                )));
            }
            if let Some((k, v)) = r.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(ClassifierFitError::NotFinite {
                    feature: features[k].to_string(),
                    row: i,
                    value: *v,
                });
            }
        }
        let right = y.iter().filter(|&&b| b).count();
        if right == 0 || right == y.len() {
            return Err(ClassifierFitError::OneClass {
                right,
                wrong: y.len() - right,
            });
        }
        let n = x.len();
        let mean: Vec<f64> = (0..p)
            .map(|k| x.iter().map(|r| r[k]).sum::<f64>() / n as f64)
            .collect();
        let scale: Vec<f64> = (0..p)
            .map(|k| {
                let v = x.iter().map(|r| (r[k] - mean[k]).powi(2)).sum::<f64>() / n as f64;
                v.sqrt().max(1e-6)
            })
            .collect();
        let z = |i: usize, k: usize| (x[i][k] - mean[k]) / scale[k];
        // β = (bias, weights); start from the base rate.
        let mut beta = vec![0.0; p + 1];
        let rate = right as f64 / n as f64;
        beta[0] = (rate / (1.0 - rate)).ln();
        let ridge = l2.max(1e-9).sqrt();
        for _ in 0..50 {
            let eta: Vec<f64> = (0..n)
                .map(|i| beta[0] + (0..p).map(|k| beta[k + 1] * z(i, k)).sum::<f64>())
                .collect();
            let mu: Vec<f64> = eta.iter().map(|&e| sigmoid(e)).collect();
            // Weighted least squares for the Newton step, the ridge as extra rows.
            let w: Vec<f64> = mu.iter().map(|m| (m * (1.0 - m)).max(1e-6)).collect();
            let a = Mat::<f64>::from_fn(n + p, p + 1, |i, j| {
                if i < n {
                    let v = if j == 0 { 1.0 } else { z(i, j - 1) };
                    v * w[i].sqrt()
                } else if j == i - n + 1 {
                    ridge
                } else {
                    0.0
                }
            });
            let b = Mat::<f64>::from_fn(n + p, 1, |i, _| {
                if i < n {
                    let yi = if y[i] { 1.0 } else { 0.0 };
                    // Working response of IRLS.
                    (eta[i] + (yi - mu[i]) / w[i]) * w[i].sqrt()
                } else {
                    0.0
                }
            });
            let sol = a.qr().solve_lstsq(&b);
            let next: Vec<f64> = (0..=p).map(|k| sol[(k, 0)]).collect();
            let change = next
                .iter()
                .zip(&beta)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            beta = next;
            if change < 1e-8 {
                break;
            }
        }
        Ok(Logistic {
            features: features.iter().map(|s| s.to_string()).collect(),
            mean,
            scale,
            weights: beta[1..].to_vec(),
            bias: beta[0],
        })
    }

    /// P(right | x).
    pub fn probability(&self, x: &[f64]) -> f64 {
        sigmoid(self.log_odds(x))
    }

    /// The log-odds of `x`, and what each feature adds to it.
    pub fn log_odds(&self, x: &[f64]) -> f64 {
        self.bias + self.contributions(x).iter().sum::<f64>()
    }

    /// What each feature adds to the log-odds at `x` (0 for a missing or non-finite value).
    pub fn contributions(&self, x: &[f64]) -> Vec<f64> {
        (0..self.weights.len())
            .map(|k| {
                let v = x.get(k).copied().unwrap_or(self.mean[k]);
                let v = if v.is_finite() { v } else { self.mean[k] };
                self.weights[k] * (v - self.mean[k]) / self.scale[k]
            })
            .collect()
    }

    /// Checks a loaded model for consistency; says what is wrong.
    pub fn check(&self) -> Result<(), String> {
        let p = self.features.len();
        if p == 0 || self.mean.len() != p || self.scale.len() != p || self.weights.len() != p {
            return Err(format!(
                "classifier has {p} features but {} means, {} scales, {} weights",
                self.mean.len(),
                self.scale.len(),
                self.weights.len()
            ));
        }
        let all = self
            .mean
            .iter()
            .chain(&self.scale)
            .chain(&self.weights)
            .chain(std::iter::once(&self.bias));
        if all.clone().any(|v| !v.is_finite()) || self.scale.iter().any(|s| *s <= 0.0) {
            return Err("classifier values must be finite, scales positive".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_fit_separates_a_labelled_toy_set_with_calibrated_probabilities() {
        // Right matches: small distance, much support; wrong: the opposite, overlapping a bit.
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for i in 0..2000 {
            let right = i % 2 == 0;
            let d: f64 = if right { 0.3 } else { 1.2 } + rng.random_range(-0.5..0.5);
            let s: f64 = if right { 0.9 } else { 0.5 } + rng.random_range(-0.3..0.3);
            let noise: f64 = rng.random_range(-1.0..1.0); // carries nothing
            x.push(vec![d, s, noise]);
            y.push(right);
        }
        let m = Logistic::fit(&["distance", "support", "noise"], &x, &y, 1e-3).unwrap();
        m.check().unwrap();
        assert!(m.weights[0] < -1.0 && m.weights[1] > 1.0, "{m:?}");
        assert!(m.weights[2].abs() < 0.3 * m.weights[0].abs(), "{m:?}");
        // Clear cases are decided, the middle is uncertain.
        assert!(m.probability(&[0.1, 1.0, 0.0]) > 0.99);
        assert!(m.probability(&[1.5, 0.3, 0.0]) < 0.01);
        let mid = m.probability(&[0.75, 0.7, 0.0]);
        assert!(mid > 0.1 && mid < 0.9, "{mid}");
        // Calibrated: among the uncertain examples, the share that is right is about the mean
        // probability given to them.
        let (mut n, mut r, mut sum) = (0, 0, 0.0);
        for (xi, yi) in x.iter().zip(&y) {
            let p = m.probability(xi);
            if (0.2..0.9).contains(&p) {
                n += 1;
                r += *yi as usize;
                sum += p;
            }
        }
        let (share, mean) = (r as f64 / n as f64, sum / n as f64);
        assert!(
            n > 40 && (share - mean).abs() < 0.12,
            "{r}/{n} right, mean p {mean}"
        );
    }

    #[test]
    fn bad_examples_are_refused_with_what_is_wrong() {
        let e = Logistic::fit(&["a"], &[vec![1.0], vec![2.0]], &[true, true], 1e-3).unwrap_err();
        assert!(matches!(
            e,
            ClassifierFitError::OneClass { right: 2, wrong: 0 }
        ));
        let e = Logistic::fit(&["a"], &[vec![f64::NAN], vec![2.0]], &[true, false], 1e-3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("'a'") && e.contains("example 0"), "{e}");
        let e = Logistic::fit(&["a", "b"], &[vec![1.0]], &[true], 1e-3).unwrap_err();
        assert!(matches!(e, ClassifierFitError::Shape(_)));
    }
}
