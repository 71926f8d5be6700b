//! Learning-rate schedules, as factors applied to every parameter group's base rate.
//!
//! Stage 1 uses NeuS's schedule ([`LrSchedule::WarmupCosine`]): a linear warm-up from 0 over
//! `warm_up` iterations, then a cosine decay from 1 to `alpha` at iteration `end`. Stage 2's
//! rates are constant in IRON (`alpha = 1`); a `hold` at 1 before the cosine lets a decay
//! start late. In a config file:
//!
//! ```toml
//! [train.schedule]
//! kind = "warmup_cosine"
//! warm_up = 5000
//! hold = 0
//! end = 100000
//! alpha = 0.05
//! ```
//!
//! or `schedule = { kind = "constant" }`.
//!
//! Iterations are counted from 0: the update made at iteration `it` (the `it`-th call of the
//! optimizer, 0-based) uses `factor(it)`, as NeuS does (so its very first update has rate 0).

use std::f64::consts::PI;

use anyhow::{Result, ensure};
use serde::{Deserialize, Serialize};

/// A learning-rate schedule: [`LrSchedule::factor`] multiplies the base learning rates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LrSchedule {
    /// Factor 1 at every iteration (stage 2).
    Constant,
    /// NeuS: `it / warm_up` for `it < warm_up`, then 1 for `hold` iterations (0 in NeuS), then
    /// `(cos(π·progress) + 1)/2 · (1 − alpha) + alpha` with
    /// `progress = (it − warm_up − hold) / (end − warm_up − hold)`.
    ///
    /// Iterations past `end` keep the final factor `alpha` (NeuS would let the cosine rise
    /// again; training there only happens when resuming with more iterations).
    WarmupCosine {
        /// Warm-up length in iterations (5000 in the paper); 0 disables the warm-up.
        warm_up: u64,
        /// Iterations at factor 1 between the warm-up and the decay (0 in the paper, and in
        /// configs written before the key existed).
        #[serde(default)]
        hold: u64,
        /// Iteration at which the decay reaches `alpha` (the total iterations, 100k in the
        /// paper); must exceed `warm_up + hold`.
        end: u64,
        /// Final factor (0.05 in the paper), in [0, 1].
        alpha: f64,
    },
}

impl LrSchedule {
    /// NeuS's stage-1 schedule with the paper's warm-up (5k) and final factor (0.05), ending
    /// at `end` iterations.
    pub fn neus(end: u64) -> Self {
        Self::WarmupCosine {
            warm_up: 5000,
            hold: 0,
            end,
            alpha: 0.05,
        }
    }

    /// Checks the parameters: `end > warm_up + hold` and `0 ≤ alpha ≤ 1`.
    pub fn validate(&self) -> Result<()> {
        if let Self::WarmupCosine {
            warm_up,
            hold,
            end,
            alpha,
        } = *self
        {
            ensure!(
                warm_up.checked_add(hold).is_some_and(|start| end > start),
                "learning-rate schedule: end ({end}) must be greater than warm_up + hold \
                 ({warm_up} + {hold})"
            );
            ensure!(
                (0.0..=1.0).contains(&alpha),
                "learning-rate schedule: alpha must be in [0, 1], got {alpha}"
            );
        }
        Ok(())
    }

    /// The factor at iteration `it` (0-based), in [0, 1] for valid parameters.
    pub fn factor(&self, it: u64) -> f64 {
        match *self {
            Self::Constant => 1.0,
            Self::WarmupCosine {
                warm_up,
                hold,
                end,
                alpha,
            } => {
                let start = warm_up.saturating_add(hold);
                if it < warm_up {
                    it as f64 / warm_up as f64
                } else if it < start {
                    1.0
                } else {
                    let span = end.saturating_sub(start).max(1) as f64;
                    let progress = ((it - start) as f64 / span).min(1.0);
                    ((PI * progress).cos() + 1.0) * 0.5 * (1.0 - alpha) + alpha
                }
            }
        }
    }

    /// The learning rate at iteration `it` for a base rate `base`: `base * factor(it)`.
    pub fn lr(&self, base: f64, it: u64) -> f64 {
        base * self.factor(it)
    }
}
