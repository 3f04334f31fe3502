//! Savitzky–Golay filtering as scipy 1.13 `savgol_filter(mode="interp")` computes it: least-
//! squares convolution coefficients in the interior, polynomial fits to the first and last
//! windows at the edges. Even windows are allowed (the fit is evaluated at the window's
//! fractional centre, as scipy does).

use nalgebra::{DMatrix, DVector};

/// Least-squares polynomial coefficients (lowest order first) of `ys` at positions `xs`.
fn polyfit(xs: &[f64], ys: &[f64], order: usize) -> Vec<f64> {
    let a = DMatrix::from_fn(xs.len(), order + 1, |i, j| xs[i].powi(j as i32));
    let y = DVector::from_column_slice(ys);
    let svd = a.svd(true, true);
    svd.solve(&y, 1e-14).map(|c| c.iter().copied().collect()).unwrap_or_else(|_| vec![0.0; order + 1])
}

/// Value of the `deriv`-th derivative of the polynomial `c` (lowest order first) at x.
fn polyval_deriv(c: &[f64], deriv: usize, x: f64) -> f64 {
    let mut total = 0.0;
    for (p, &coef) in c.iter().enumerate().skip(deriv) {
        let falling: f64 = (0..deriv).map(|k| (p - k) as f64).product();
        total += coef * falling * x.powi((p - deriv) as i32);
    }
    total
}

/// `savgol_filter(x, window, order, deriv, delta, mode="interp")`. `x.len() >= window`.
pub fn savgol(x: &[f64], window: usize, order: usize, deriv: usize, delta: f64) -> Vec<f64> {
    let n = x.len();
    assert!(window <= n && order < window, "savgol: window {window}, order {order}, {n} samples");
    let half = window / 2;
    let pos = if window.is_multiple_of(2) { half as f64 - 0.5 } else { half as f64 };
    // Interior: dot-product coefficients of the fit evaluated at `pos` within the window.
    let offsets: Vec<f64> = (0..window).map(|m| m as f64 - pos).collect();
    let a = DMatrix::from_fn(order + 1, window, |p, m| offsets[m].powi(p as i32));
    let mut rhs = DVector::<f64>::zeros(order + 1);
    rhs[deriv] = (1..=deriv).map(|k| k as f64).product::<f64>() / delta.powi(deriv as i32);
    let coeffs: Vec<f64> = a.svd(true, true).solve(&rhs, 1e-14).map(|c| c.iter().copied().collect()).unwrap_or_else(|_| vec![0.0; window]);
    // scipy's convolve1d puts the even kernel's window at i - half + 1 .. i + half.
    let start_offset = if window.is_multiple_of(2) { half - 1 } else { half };
    let mut out = vec![0.0; n];
    for (i, o) in out.iter_mut().enumerate() {
        if i >= start_offset && i + window - start_offset <= n {
            *o = coeffs.iter().enumerate().map(|(m, c)| c * x[i - start_offset + m]).sum();
        }
    }
    // Edges: fit the first / last window, evaluate at the edge positions.
    let xs: Vec<f64> = (0..window).map(|i| i as f64).collect();
    let scale = delta.powi(deriv as i32);
    let left = polyfit(&xs, &x[..window], order);
    for (i, o) in out.iter_mut().enumerate().take(half) {
        *o = polyval_deriv(&left, deriv, i as f64) / scale;
    }
    let right = polyfit(&xs, &x[n - window..], order);
    for (i, o) in out.iter_mut().enumerate().skip(n - half) {
        *o = polyval_deriv(&right, deriv, (i - (n - window)) as f64) / scale;
    }
    out
}

/// numpy `round(x, decimals)`: rint(x·10^d)/10^d (ties to even).
pub fn round_decimals(x: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (x * s).round_ties_even() / s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Golden values from scipy 1.13.1 (metrics reference §1.11).
    #[test]
    fn matches_scipy_on_the_reference_signal() {
        let x: Vec<f64> = (0..41)
            .map(|i| {
                let t = 0.1 * i as f64;
                (1.3 * t).sin() + 0.2 * t * t
            })
            .collect();
        let idx = [0, 1, 3, 4, 5, 20, 36, 37, 39, 40];
        let cases: [((usize, usize, usize), [f64; 10]); 5] = [
            (
                (8, 2, 0),
                [-0.00346697, 0.13417438, 0.39957480, 0.59257848, 0.71597388, 1.29915376, 1.66525051, 1.74288876, 2.10491408, 2.31681016],
            ),
            (
                (41, 2, 0),
                [0.42719868, 0.47836624, 0.57745040, 0.62536701, 0.67219997, 1.24465654, 1.58653202, 1.59868822, 1.61974968, 1.62865494],
            ),
            (
                (41, 2, 1),
                [0.51709379, 0.50625731, 0.48458433, 0.47374785, 0.46291136, 0.30036406, 0.12698028, 0.11614380, 0.09447082, 0.08363434],
            ),
            (
                (5, 2, 1),
                [1.33066708, 1.32749081, 1.31090411, 1.27739573, 1.22502993, -0.30332181, 1.39830355, 1.60548353, 2.01416254, 2.21777925],
            ),
            (
                (5, 3, 2),
                [
                    0.39107806,
                    0.17965770,
                    -0.23852033,
                    -0.43450221,
                    -0.61640084,
                    -0.46577627,
                    2.07860308,
                    2.07148929,
                    1.98680072,
                    1.93743434,
                ],
            ),
        ];
        for ((w, p, d), want) in cases {
            let y = savgol(&x, w, p, d, 0.1);
            for (k, &i) in idx.iter().enumerate() {
                assert!((y[i] - want[k]).abs() < 5e-8, "w{w} p{p} d{d} at {i}: {} vs {}", y[i], want[k]);
            }
        }
    }
}
