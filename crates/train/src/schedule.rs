//! Learning-rate schedule: linear warm-up, then cosine decay to zero (DESIGN.md §8).

use serde::{Deserialize, Serialize};

/// lr(step) = peak · step / warmup during warm-up, then
/// peak · ½ (1 + cos(π · (step − warmup) / (total − warmup))) until `total`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarmupCosine {
    /// Peak learning rate, reached at the end of warm-up.
    pub peak: f64,
    /// Warm-up steps (SFT 50, GRPO 100 in the paper).
    pub warmup_steps: usize,
    /// Total optimizer steps of the run.
    pub total_steps: usize,
}

impl WarmupCosine {
    /// The learning rate used for optimizer step `step` (0-based).
    pub fn lr(&self, step: usize) -> f64 {
        if self.warmup_steps > 0 && step < self.warmup_steps {
            // Step 0 already moves the weights: count it as the first of `warmup_steps`.
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let decay = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps.min(step)) as f64 / decay as f64).min(1.0);
        self.peak * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_reaches_the_peak_and_cosine_reaches_zero() {
        let s = WarmupCosine {
            peak: 2e-4,
            warmup_steps: 50,
            total_steps: 1000,
        };
        assert!((s.lr(0) - 2e-4 / 50.0).abs() < 1e-18);
        assert!(
            (s.lr(49) - 2e-4).abs() < 1e-18,
            "end of warm-up is the peak"
        );
        assert!((s.lr(50) - 2e-4).abs() < 1e-18, "cosine starts at the peak");
        // Halfway through the decay: cos(π/2) = 0 → half the peak.
        assert!((s.lr(525) - 1e-4).abs() < 1e-15);
        assert!(s.lr(1000).abs() < 1e-20);
        assert!(
            s.lr(5000).abs() < 1e-20,
            "past the end the rate stays at zero"
        );
        for k in 50..1000 {
            assert!(s.lr(k + 1) <= s.lr(k), "decay is monotone");
        }
    }
}
