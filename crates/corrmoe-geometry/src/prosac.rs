//! PROSAC's sampler (Chum and Matas, CVPR 2005): minimal samples drawn from the best-ranked
//! points first, the pool growing by one point at a time on the schedule that makes the `T`-th
//! sample as likely to be all-inlier as a uniform sample, where the ranking says nothing. Where
//! the ranking is good (a network's weights) the clean samples come in the first iterations.

use rand::Rng;

/// Draws the ranks (0 = best) of minimal samples of `m` out of `n_total` points.
pub(crate) struct Prosac {
    m: usize,
    n_total: usize,
    /// Current pool: the `n` best-ranked points.
    n: usize,
    /// Samples drawn so far.
    t: usize,
    /// `T_n`: the expected number of samples, out of `growth`, drawn from the best `n` alone.
    t_n: f64,
    /// `T'_n`: the sample at which the pool grows to `n + 1`.
    t_n_prime: usize,
}

impl Prosac {
    /// A sampler over `n_total ≥ m` points whose pool holds all of them after about `growth`
    /// samples.
    pub(crate) fn new(m: usize, n_total: usize, growth: usize) -> Self {
        let t_n = (0..m).fold(growth as f64, |acc, i| {
            acc * (m - i) as f64 / (n_total - i) as f64
        });
        Self {
            m,
            n_total,
            n: m,
            t: 0,
            t_n,
            t_n_prime: 1,
        }
    }

    /// The next sample's ranks into `out`: while the pool grows, its newest point and `m - 1`
    /// others of the pool; once it holds every point, `m` of them uniformly.
    pub(crate) fn draw(&mut self, rng: &mut impl Rng, out: &mut Vec<usize>) {
        self.t += 1;
        if self.t == self.t_n_prime && self.n < self.n_total {
            let next = self.t_n * (self.n + 1) as f64 / (self.n + 1 - self.m) as f64;
            self.t_n_prime += (next - self.t_n).ceil() as usize;
            self.t_n = next;
            self.n += 1;
        }
        out.clear();
        if self.t_n_prime >= self.t && self.n < self.n_total {
            out.extend(rand::seq::index::sample(rng, self.n - 1, self.m - 1));
            out.push(self.n - 1);
        } else {
            out.extend(rand::seq::index::sample(rng, self.n, self.m));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The first samples come from the top of the ranking, every sample is of distinct points
    /// within the pool, and the pool reaches every point near the growth horizon (each step's
    /// rounding up delays it by at most one sample).
    #[test]
    fn samples_start_at_the_top_and_reach_every_point() {
        let (m, n, growth) = (5, 200, 2000);
        let mut p = Prosac::new(m, n, growth);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut s = Vec::new();
        let mut seen_worst = false;
        for t in 0..growth + n {
            p.draw(&mut rng, &mut s);
            let mut sorted = s.clone();
            sorted.sort_unstable();
            sorted.dedup();
            assert_eq!(sorted.len(), m, "sample {t}: {s:?}");
            assert!(
                s.iter().all(|&r| r < p.n),
                "sample {t}: {s:?} outside {}",
                p.n
            );
            if t < 10 {
                assert!(s.iter().all(|&r| r < 20), "sample {t}: {s:?}");
            }
            seen_worst |= s.contains(&(n - 1));
        }
        assert_eq!(p.n, n);
        assert!(seen_worst);
    }
}
