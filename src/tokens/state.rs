//! SPEC section 5's state of a Gaussian component and its inverse, and the token features.

/// The state of a component of weight pi, mean mu and covariance Sigma (metres):
/// (mu - c) / s_p, log L00, log L11, log L22, L10, L20, L21 of the Cholesky factor of
/// Sigma / s_p^2, log pi.
pub fn state(
    weight: f64,
    mean: [f64; 3],
    covariance: &[[f64; 3]; 3],
    centre: [f64; 3],
    s_p: f64,
) -> [f32; 10] {
    let s = covariance.map(|row| row.map(|v| v / (s_p * s_p)));
    let l00 = s[0][0].max(1e-30).sqrt();
    let l10 = s[1][0] / l00;
    let l20 = s[2][0] / l00;
    let l11 = (s[1][1] - l10 * l10).max(1e-30).sqrt();
    let l21 = (s[2][1] - l20 * l10) / l11;
    let l22 = (s[2][2] - l20 * l20 - l21 * l21).max(1e-30).sqrt();
    let m = std::array::from_fn::<f64, 3, _>(|a| (mean[a] - centre[a]) / s_p);
    [
        m[0],
        m[1],
        m[2],
        l00.ln(),
        l11.ln(),
        l22.ln(),
        l10,
        l20,
        l21,
        weight.ln(),
    ]
    .map(|v| v as f32)
}

/// A state back to a mean and covariance in metres.
pub fn gaussian_of(state: &[f32], centre: [f64; 3], s_p: f64) -> ([f64; 3], [[f64; 3]; 3]) {
    let s = |i: usize| state[i] as f64;
    let mean = [0, 1, 2].map(|a| s(a) * s_p + centre[a]);
    let l = [
        [s(3).exp(), 0.0, 0.0],
        [s(6), s(4).exp(), 0.0],
        [s(7), s(8), s(5).exp()],
    ];
    let cov = std::array::from_fn(|r| {
        std::array::from_fn(|c| (0..3).map(|k| l[r][k] * l[c][k]).sum::<f64>() * s_p * s_p)
    });
    (mean, cov)
}

/// The features: mean colour (0..1) and ln(max(hard count, 1)) / 10.
pub fn features(rgb: [f64; 3], hard_count: usize) -> [f32; 4] {
    [
        rgb[0] as f32,
        rgb[1] as f32,
        rgb[2] as f32,
        ((hard_count.max(1) as f64).ln() / 10.0) as f32,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_and_gaussian_of_are_inverse() {
        let cov = [[0.04, 0.01, 0.0], [0.01, 0.09, -0.02], [0.0, -0.02, 0.01]];
        let (centre, mean) = ([1.0, 0.0, -2.0], [1.5, 0.8, -2.4]);
        let s = state(0.25, mean, &cov, centre, 2.0);
        assert!((s[9] as f64 - 0.25f64.ln()).abs() < 1e-6);
        let (m, c) = gaussian_of(&s, centre, 2.0);
        for a in 0..3 {
            assert!((m[a] - mean[a]).abs() < 1e-6, "{m:?}");
            for b in 0..3 {
                assert!((c[a][b] - cov[a][b]).abs() < 1e-6, "{c:?}");
            }
        }
    }
}
