//! From the graph's normalised Gaussian to a safe controller command.
//!
//! a = clamp(x * std + mean, low, high), with x the Gaussian's mean (default) or a sample
//! x = mean + std * z, z ~ N(0, 1) from a seeded generator (`--sample SEED`). A non-finite
//! result is never emitted: the configured safe action goes out instead and the event is
//! counted.

use crate::policy::Gaussian;
use monolift_artifact::manifest::ActionSpec;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SafeAction {
    /// Zero motion (clamped into the bounds).
    Zero,
    /// Repeat the last action that was sent (zero motion if none was).
    Hold,
}

/// SplitMix64 + Box–Muller: a small, seedable normal generator (reproducible sampling).
pub struct Normal {
    state: u64,
    spare: Option<f64>,
}

impl Normal {
    pub fn new(seed: u64) -> Normal {
        Normal {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            spare: None,
        }
    }
    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    pub fn sample(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * t.sin());
        r * t.cos()
    }
}

pub struct ActionMapper {
    spec: ActionSpec,
    safe: SafeAction,
    sampler: Option<Normal>,
    last: Vec<f32>,
    out: Vec<f32>,
    pub nonfinite_events: u64,
}

impl ActionMapper {
    pub fn new(spec: ActionSpec, safe: SafeAction, sample_seed: Option<u64>) -> ActionMapper {
        let zero = Self::zero_of(&spec);
        ActionMapper {
            out: zero.clone(),
            last: zero,
            spec,
            safe,
            sampler: sample_seed.map(Normal::new),
            nonfinite_events: 0,
        }
    }

    fn zero_of(spec: &ActionSpec) -> Vec<f32> {
        spec.low
            .iter()
            .zip(&spec.high)
            .map(|(l, h)| 0f32.clamp(*l, *h))
            .collect()
    }

    /// The safe action under the configured policy.
    pub fn safe_action(&self) -> Vec<f32> {
        match self.safe {
            SafeAction::Zero => Self::zero_of(&self.spec),
            SafeAction::Hold => self.last.clone(),
        }
    }

    /// Map one policy output; `None` (inference failed) also yields the safe action.
    /// Returns (action, was_safe_substitute).
    pub fn map(&mut self, g: Option<&Gaussian>) -> (&[f32], bool) {
        let s = &self.spec;
        let mut finite = g.is_some();
        if let Some(g) = g {
            for i in 0..s.dim {
                let z = match self.sampler.as_mut() {
                    Some(n) => n.sample() as f32,
                    None => 0.0,
                };
                let x = g.mean[i] + g.std[i] * z;
                let a = x * s.std[i] + s.mean[i];
                finite &= a.is_finite() && g.std[i].is_finite();
                self.out[i] = a.clamp(s.low[i], s.high[i]);
            }
        }
        if !finite {
            if g.is_some() {
                self.nonfinite_events += 1;
            }
            let safe = self.safe_action();
            self.out.copy_from_slice(&safe);
            return (&self.out, true);
        }
        self.last.copy_from_slice(&self.out);
        (&self.out, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ActionSpec {
        ActionSpec {
            dim: 2,
            mean: vec![0.5, 0.0],
            std: vec![2.0, 1.0],
            low: vec![-1.0, -1.0],
            high: vec![1.0, 0.25],
        }
    }

    #[test]
    fn unnormalises_and_clamps() {
        let mut m = ActionMapper::new(spec(), SafeAction::Zero, None);
        let g = Gaussian {
            mean: vec![-0.1, 3.0],
            std: vec![1.0, 1.0],
        };
        let (a, safe) = m.map(Some(&g));
        assert!(!safe);
        assert!((a[0] - 0.3).abs() < 1e-6); // -0.1 * 2 + 0.5
        assert_eq!(a[1], 0.25); // 3.0 clamped to high
    }

    #[test]
    fn non_finite_gives_the_safe_action() {
        let mut m = ActionMapper::new(spec(), SafeAction::Hold, None);
        let ok = Gaussian {
            mean: vec![0.0, 0.1],
            std: vec![1.0, 1.0],
        };
        let held = m.map(Some(&ok)).0.to_vec();
        let bad = Gaussian {
            mean: vec![f32::NAN, 0.0],
            std: vec![1.0, 1.0],
        };
        let (a, safe) = m.map(Some(&bad));
        assert!(safe);
        assert_eq!(a, held.as_slice());
        assert_eq!(m.nonfinite_events, 1);
        let mut z = ActionMapper::new(spec(), SafeAction::Zero, None);
        assert_eq!(z.map(Some(&bad)).0, &[0.0, 0.0]);
    }

    #[test]
    fn sampling_is_seeded_and_has_the_right_spread() {
        let mut a = Normal::new(7);
        let mut b = Normal::new(7);
        let xs: Vec<f64> = (0..20000).map(|_| a.sample()).collect();
        assert!(xs.iter().zip((0..20000).map(|_| b.sample())).all(|(x, y)| *x == y));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }
}
