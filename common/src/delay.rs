//! A delay channel for the simulator: messages become visible `delay` after they were sent,
//! as eq (22) delays the signals between master and slave, plus an optional jitter that keeps
//! their order (a stream: a message never overtakes the one before it, as through TCP or
//! netem's stream relay). Preallocated, so sending and receiving do not allocate once the line
//! has filled to its steady size.

use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone)]
pub struct DelayLine<T> {
    delay_s: f64,
    /// `(sent, extra delay, message)`: due at `sent + extra + delay_s`.
    queue: VecDeque<(f64, f64, T)>,
    /// When the oldest message was sent (infinite: none queued), so the usual "nothing due
    /// yet" costs one comparison.
    oldest_sent_s: f64,
}

impl<T: Copy> DelayLine<T> {
    /// `rate_hz`: how often messages are sent, to size the buffer for the delay.
    pub fn new(delay_s: f64, rate_hz: f64) -> DelayLine<T> {
        DelayLine::with_room(delay_s, delay_s, rate_hz)
    }

    /// A line that starts at `delay_s` with room for `max_delay_s` without allocating.
    pub fn with_room(delay_s: f64, max_delay_s: f64, rate_hz: f64) -> DelayLine<T> {
        let capacity = (delay_s.max(max_delay_s) * rate_hz).ceil() as usize + 16;
        DelayLine {
            delay_s,
            queue: VecDeque::with_capacity(capacity),
            oldest_sent_s: f64::INFINITY,
        }
    }

    /// Changes the delay from now on: messages in flight arrive `delay_s` after they were sent
    /// (a longer delay holds them back, a shorter one releases them at once).
    pub fn set_delay(&mut self, delay_s: f64) {
        self.delay_s = delay_s;
    }

    pub fn send(&mut self, t_s: f64, msg: T) {
        self.send_with(t_s, 0.0, msg);
    }

    /// Sends with `extra_s` of delay on top of the line's (jitter, may be negative, but the
    /// total never below zero), kept in order: never due before the message sent before it.
    pub fn send_with(&mut self, t_s: f64, extra_s: f64, msg: T) {
        let extra_s = extra_s.max(-self.delay_s);
        let extra_s = match self.queue.back() {
            Some(&(sent, extra, _)) => extra_s.max(sent + extra - t_s),
            None => extra_s,
        };
        if self.queue.is_empty() {
            self.oldest_sent_s = t_s + extra_s;
        }
        self.queue.push_back((t_s, extra_s, msg));
    }

    /// The newest message that has arrived by `t_s`, if any arrived since the last call.
    #[inline]
    pub fn receive(&mut self, t_s: f64) -> Option<T> {
        self.receive_with_extra(t_s).map(|(m, _)| m)
    }

    /// [`Self::receive`], with the extra delay that message had (s).
    #[inline]
    pub fn receive_with_extra(&mut self, t_s: f64) -> Option<(T, f64)> {
        let due = t_s - self.delay_s + 1e-12;
        if self.oldest_sent_s > due || self.oldest_sent_s.is_nan() {
            return None;
        }
        let mut latest = None;
        while let Some(&(sent, extra, msg)) = self.queue.front() {
            if sent + extra <= due {
                latest = Some((msg, extra));
                self.queue.pop_front();
            } else {
                break;
            }
        }
        self.oldest_sent_s = self.queue.front().map_or(f64::INFINITY, |m| m.0 + m.1);
        latest
    }
}

/// Correlated jitter of a link's delay: an AR(1) sequence of normal samples with standard
/// deviation `std_s` and correlation `correlation` between successive messages (netem's
/// `jitter_dist=normal`, `jitter_correlation`), seeded.
#[derive(Debug, Clone)]
pub struct Jitter {
    std_s: f64,
    correlation: f64,
    state: f64,
    rng: ChaCha8Rng,
}

impl Jitter {
    pub fn new(std_s: f64, correlation: f64, seed: u64) -> Jitter {
        Jitter {
            std_s,
            correlation,
            state: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The next message's extra delay (s): zero-mean, `std_s` in the stationary state.
    pub fn sample(&mut self) -> f64 {
        if self.std_s == 0.0 {
            return 0.0;
        }
        let n: f64 = StandardNormal.sample(&mut self.rng);
        let r = self.correlation;
        self.state = r * self.state + (1.0 - r * r).sqrt() * n;
        self.std_s * self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_keeps_the_order_and_its_spread() {
        let mut d = DelayLine::new(0.5, 1000.0);
        let mut j = Jitter::new(0.15, 0.99, 7);
        let n = 200_000;
        let samples: Vec<f64> = (0..n).map(|_| j.sample()).collect();
        let mean = samples.iter().sum::<f64>() / n as f64;
        let std = (samples.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!(
            mean.abs() < 0.03 && (std - 0.15).abs() < 0.03,
            "{mean} {std}"
        );
        // Successive messages sent 1 ms apart are received in order, none before its time.
        let (mut last, mut got) = (None, 0);
        for k in 0..20_000usize {
            let t = k as f64 * 1e-3;
            d.send_with(t, samples[k], k);
            if let Some((m, extra)) = d.receive_with_extra(t) {
                assert!(last.is_none_or(|l| m > l), "{m} after {last:?}");
                let sent = m as f64 * 1e-3;
                assert!(sent + 0.5 + extra <= t + 1e-9 && extra >= samples[m] - 1e-12);
                last = Some(m);
                got += 1;
            }
        }
        assert!(got > 1000, "{got}");
    }

    #[test]
    fn delivers_after_the_delay_newest_first() {
        let mut d = DelayLine::new(0.5, 10.0);
        for k in 0..10 {
            d.send(k as f64 * 0.1, k);
        }
        assert_eq!(d.receive(0.45), None);
        assert_eq!(d.receive(0.5), Some(0));
        assert_eq!(d.receive(0.5), None);
        assert_eq!(d.receive(0.85), Some(3));
    }
}
