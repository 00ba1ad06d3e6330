//! Univariate polynomials (coefficients in ascending order) and a robust real-root finder.
//!
//! Roots are isolated between the real roots of the derivative (found recursively), where the
//! polynomial is monotone, and then refined by bracketed Newton iteration. This never misses a
//! simple real root inside the Cauchy bound and needs no eigen-solver.

/// `p(x)` by Horner's rule.
pub(crate) fn eval(p: &[f64], x: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, &c| acc * x + c)
}

/// Product of two polynomials.
pub(crate) fn mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, &x) in a.iter().enumerate() {
        for (j, &y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

/// Sum of two polynomials.
pub(crate) fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len().max(b.len())];
    for (i, &x) in a.iter().enumerate() {
        out[i] += x;
    }
    for (i, &y) in b.iter().enumerate() {
        out[i] += y;
    }
    out
}

/// `s * a`.
pub(crate) fn scale(a: &[f64], s: f64) -> Vec<f64> {
    a.iter().map(|&x| x * s).collect()
}

/// Highest degree [`real_roots`] handles (the five-point solver needs 10).
const MAX_DEG: usize = 16;

/// Real roots of `p`, sorted ascending. Leading coefficients below `1e-14 · max|c|` are dropped
/// (their roots lie beyond any sensible range).
pub(crate) fn real_roots(p: &[f64]) -> Vec<f64> {
    let max = p.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !max.is_finite() || max == 0.0 {
        return Vec::new();
    }
    let mut n = p.len();
    while n > 0 && p[n - 1].abs() <= 1e-14 * max {
        n -= 1;
    }
    assert!(n <= MAX_DEG + 1, "real_roots: degree {} > {MAX_DEG}", n - 1);
    // Normalise so that the leading coefficient is 1.
    let lead = p[n - 1];
    let mut q = [0.0; MAX_DEG + 1];
    for (d, &c) in q.iter_mut().zip(&p[..n]) {
        *d = c / lead;
    }
    let q = &q[..n];
    if n <= 1 {
        return Vec::new();
    }
    // By Gauss–Lucas, the real roots of every derivative also lie within this bound.
    let bound = root_bound(q) * (1.0 + 1e-12) + f64::MIN_POSITIVE;
    let mut out = [0.0; MAX_DEG];
    let k = roots_monic(q, bound, 1e-15, &mut out);
    out[..k].to_vec()
}

/// Fujiwara's bound on the moduli of the roots of a monic polynomial (much tighter than
/// Cauchy's when the coefficients vary widely).
fn root_bound(q: &[f64]) -> f64 {
    let n = q.len() - 1;
    let mut m = 0.0f64;
    for k in 1..=n {
        let c = q[n - k].abs() / if k == n { 2.0 } else { 1.0 };
        if c > 0.0 {
            m = m.max(c.powf(1.0 / k as f64));
        }
    }
    2.0 * m
}

/// Real roots in `(-bound, bound)` of a monic polynomial, written sorted into `out`; returns
/// their number. `tol` is the relative precision asked of each root (the critical points that
/// only bracket roots of the level above need far less than full precision).
fn roots_monic(q: &[f64], bound: f64, tol: f64, out: &mut [f64; MAX_DEG]) -> usize {
    let deg = q.len() - 1;
    match deg {
        0 => 0,
        1 => {
            out[0] = -q[0];
            1
        }
        2 => {
            let (b, c) = (q[1], q[0]);
            let disc = b * b - 4.0 * c;
            if disc < 0.0 {
                return 0;
            }
            let s = disc.sqrt();
            // Numerically stable pair.
            let r1 = -0.5 * (b + if b < 0.0 { -s } else { s });
            let (a, z) = if r1 != 0.0 { (r1, c / r1) } else { (0.0, 0.0) };
            out[0] = a.min(z);
            out[1] = a.max(z);
            2
        }
        _ => {
            // Monic derivative.
            let mut dm = [0.0; MAX_DEG + 1];
            let dn = deg as f64;
            for i in 1..=deg {
                dm[i - 1] = q[i] * i as f64 / dn;
            }
            let mut crit = [0.0; MAX_DEG];
            let nc = roots_monic(&dm[..deg], bound, 1e-10, &mut crit);
            let mut knots = [0.0; MAX_DEG + 2];
            knots[0] = -bound;
            let mut nk = 1;
            for &c in &crit[..nc] {
                if c > -bound && c < bound {
                    knots[nk] = c;
                    nk += 1;
                }
            }
            knots[nk] = bound;
            nk += 1;
            let knots = &knots[..nk];
            let mut count = 0;
            let mut push = |out: &mut [f64; MAX_DEG], x: f64| {
                if count < MAX_DEG
                    && !out[..count]
                        .iter()
                        .any(|&r| (r - x).abs() <= 1e-12 * (1.0 + x.abs()))
                {
                    out[count] = x;
                    count += 1;
                }
            };
            let mut flo = eval(q, knots[0]);
            for w in 0..nk - 1 {
                let (lo, hi) = (knots[w], knots[w + 1]);
                let fhi = eval(q, hi);
                if flo == 0.0 {
                    push(out, lo);
                } else if (flo < 0.0) != (fhi < 0.0) && fhi != 0.0 {
                    push(out, bracketed_root(q, lo, hi, flo, tol));
                } else if fhi == 0.0 {
                    push(out, hi);
                }
                // Even-multiplicity roots touch zero at a critical point without a sign change.
                if w + 1 < nk - 1 && fhi != 0.0 {
                    let ax = hi.abs();
                    let scale_at = q.iter().rev().fold(0.0, |acc, c| acc * ax + c.abs());
                    if fhi.abs() <= 1e-12 * scale_at {
                        push(out, hi);
                    }
                }
                flo = fhi;
            }
            out[..count].sort_by(f64::total_cmp);
            count
        }
    }
}

/// `(p(x), p'(x))` by Horner's rule.
fn eval_with_derivative(p: &[f64], x: f64) -> (f64, f64) {
    let mut f = 0.0;
    let mut d = 0.0;
    for &c in p.iter().rev() {
        d = d * x + f;
        f = f * x + c;
    }
    (f, d)
}

/// Root of a polynomial that is monotone on `[lo, hi]` with a sign change there: Newton steps,
/// replaced by bisection whenever they would leave the bracket or fail to halve the step.
fn bracketed_root(q: &[f64], lo: f64, hi: f64, flo: f64, tol: f64) -> f64 {
    // Orient so that p(a) < 0 < p(b).
    let (mut a, mut b) = if flo < 0.0 { (lo, hi) } else { (hi, lo) };
    let mut x = 0.5 * (lo + hi);
    let mut step_old = (hi - lo).abs();
    let mut step = step_old;
    let (mut f, mut df) = eval_with_derivative(q, x);
    for _ in 0..200 {
        let newton_bad = ((x - b) * df - f) * ((x - a) * df - f) > 0.0;
        let slow = (2.0 * f).abs() > (step_old * df).abs();
        step_old = step;
        if newton_bad || slow || df == 0.0 {
            step = 0.5 * (b - a);
            x = a + step;
        } else {
            step = f / df;
            x -= step;
        }
        let eps = tol.max(4.0 * f64::EPSILON) * x.abs().max(f64::MIN_POSITIVE);
        if step.abs() <= eps {
            return x;
        }
        (f, df) = eval_with_derivative(q, x);
        if f == 0.0 {
            return x;
        }
        if f < 0.0 {
            a = x;
        } else {
            b = x;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roots_of_known_polynomials() {
        // (x-1)(x+2)(x-3)(x-0.5) (x^2+1)
        let mut p = vec![1.0];
        for r in [1.0, -2.0, 3.0, 0.5] {
            p = mul(&p, &[-r, 1.0]);
        }
        p = mul(&p, &[1.0, 0.0, 1.0]);
        let roots = real_roots(&p);
        let want = [-2.0, 0.5, 1.0, 3.0];
        assert_eq!(roots.len(), 4, "{roots:?}");
        for (r, w) in roots.iter().zip(want) {
            assert!((r - w).abs() < 1e-10, "{r} vs {w}");
        }
    }

    #[test]
    fn double_root_is_found() {
        // (x-2)^2 (x+1) (x^2 + 3)
        let p = mul(
            &mul(&mul(&[-2.0, 1.0], &[-2.0, 1.0]), &[1.0, 1.0]),
            &[3.0, 0.0, 1.0],
        );
        let roots = real_roots(&p);
        assert!(roots.iter().any(|r| (r + 1.0).abs() < 1e-10), "{roots:?}");
        assert!(roots.iter().any(|r| (r - 2.0).abs() < 1e-6), "{roots:?}");
    }

    #[test]
    fn degree_ten_with_wide_spread() {
        let want = [-30.0, -1.5, -0.01, 0.002, 0.7, 4.0, 25.0];
        let mut p = vec![1.0];
        for r in want {
            p = mul(&p, &[-r, 1.0]);
        }
        p = mul(&p, &[2.0, 1.0, 1.0]);
        p = mul(&p, &[5.0, 1.0]);
        let roots = real_roots(&p);
        assert_eq!(roots.len(), 8, "{roots:?}");
        for w in want.iter().chain([-5.0].iter()) {
            assert!(
                roots.iter().any(|r| (r - w).abs() < 1e-9 * (1.0 + w.abs())),
                "missing {w} in {roots:?}"
            );
        }
    }
}
