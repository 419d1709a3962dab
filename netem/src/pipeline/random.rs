//! The pipeline's random sources: a seeded ChaCha8 stream per link, connection and direction,
//! the fixed set of uniforms drawn per packet, and the jitter distributions built from them.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::settings::JitterDist;

/// Pareto shape: 3 gives a finite variance and a long right tail.
const PARETO_ALPHA: f64 = 3.0;
/// Cap on standardized jitter samples so a Pareto draw cannot stall a link for hours.
const MAX_Z: f64 = 30.0;

/// RNG stream id for (link index, connection/session index, direction).
pub fn stream_id(link: usize, conn: u64, up: bool) -> u64 {
    ((link as u64) << 48) ^ (conn << 1) ^ u64::from(!up)
}

/// One direction's random numbers: ChaCha8 seeded with `seed` on stream `stream`.
#[derive(Debug, Clone)]
pub(super) struct Source(ChaCha8Rng);

/// The fixed set of uniform draws made for every packet.
pub(super) struct Draws {
    pub(super) loss: f64,
    pub(super) ge_loss: f64,
    pub(super) ge_trans: f64,
    pub(super) dup: f64,
    pub(super) reorder: f64,
    pub(super) jitter: [f64; 3],
    pub(super) dup_jitter: [f64; 3],
}

impl Source {
    pub(super) fn new(seed: u64, stream: u64) -> Source {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Source(rng)
    }

    /// The next packet's draws: always the same number, whatever the settings.
    pub(super) fn draws(&mut self) -> Draws {
        let mut u = || self.0.gen::<f64>();
        Draws {
            loss: u(),
            ge_loss: u(),
            ge_trans: u(),
            dup: u(),
            reorder: u(),
            jitter: [u(), u(), u()],
            dup_jitter: [u(), u(), u()],
        }
    }
}

/// A sample with mean 0 and standard deviation 1 from three uniforms in [0, 1).
pub(super) fn standardized(dist: JitterDist, u: [f64; 3]) -> f64 {
    let normal = || {
        // Box–Muller; 1-u is in (0, 1] so ln is finite.
        (-2.0 * (1.0 - u[0]).ln()).sqrt() * (2.0 * std::f64::consts::PI * u[1]).cos()
    };
    let pareto = |v: f64| {
        let a = PARETO_ALPHA;
        let x = (1.0 - v).powf(-1.0 / a);
        let mean = a / (a - 1.0);
        let std = (a / ((a - 1.0).powi(2) * (a - 2.0))).sqrt();
        (x - mean) / std
    };
    let z = match dist {
        JitterDist::Uniform => (2.0 * u[0] - 1.0) * 3f64.sqrt(),
        JitterDist::Normal => normal(),
        JitterDist::Pareto => pareto(u[2]),
        JitterDist::Paretonormal => {
            (0.25 * normal() + 0.75 * pareto(u[2])) / (0.25f64.powi(2) + 0.75f64.powi(2)).sqrt()
        }
    };
    z.clamp(-MAX_Z, MAX_Z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_ids_are_distinct() {
        let mut ids = std::collections::HashSet::new();
        for link in 0..4 {
            for conn in 0..100 {
                for up in [true, false] {
                    assert!(ids.insert(stream_id(link, conn, up)));
                }
            }
        }
    }
}
