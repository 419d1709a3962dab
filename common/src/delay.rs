//! A constant-delay channel for the simulator: messages become visible `delay` after they
//! were sent, as eq (22) delays the signals between master and slave. Preallocated, so
//! sending and receiving do not allocate once the line has filled to its steady size.

use std::collections::VecDeque;

#[derive(Debug, Clone)]
pub struct DelayLine<T> {
    delay_s: f64,
    queue: VecDeque<(f64, T)>,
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
        if self.queue.is_empty() {
            self.oldest_sent_s = t_s;
        }
        self.queue.push_back((t_s, msg));
    }

    /// The newest message that has arrived by `t_s`, if any arrived since the last call.
    #[inline]
    pub fn receive(&mut self, t_s: f64) -> Option<T> {
        let due = t_s - self.delay_s + 1e-12;
        if self.oldest_sent_s > due || self.oldest_sent_s.is_nan() {
            return None;
        }
        let mut latest = None;
        while let Some(&(sent, msg)) = self.queue.front() {
            if sent <= due {
                latest = Some(msg);
                self.queue.pop_front();
            } else {
                break;
            }
        }
        self.oldest_sent_s = self.queue.front().map_or(f64::INFINITY, |m| m.0);
        latest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
