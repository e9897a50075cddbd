//! The arithmetic of the native EM fit: f32 (the `cpu` backend) or f64 (the reference).

/// The arithmetic the native fit runs in.
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
{
    /// Below this, e^x rounds to +0 (e^x < half the least subnormal).
    const EXP_ZERO_BELOW: Self;
    fn of(v: f64) -> Self;
    fn f64(self) -> f64;
    fn sqrt(self) -> Self;
    fn ln(self) -> Self;
    fn exp(self) -> Self;
    /// e^x, the same bits as `exp`, without the library call where the result is +0 (libm's
    /// underflow path, errno included, had cost more than the exponentials themselves).
    fn exp_or_zero(self) -> Self {
        if self < Self::EXP_ZERO_BELOW {
            Self::of(0.0)
        } else {
            self.exp()
        }
    }
}

macro_rules! real {
    ($t:ty, $zero_below:expr) => {
        impl Real for $t {
            const EXP_ZERO_BELOW: Self = $zero_below;
            fn of(v: f64) -> Self {
                v as $t
            }
            fn f64(self) -> f64 {
                self as f64
            }
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
        }
    };
}
// ln(2^-150) = -103.97 and ln(2^-1075) = -745.13, with a margin for any libm.
real!(f32, -110.0);
real!(f64, -750.0);

#[cfg(test)]
mod tests {
    use super::Real;

    /// The shortcut's thresholds are where libm's exponentials already give +0, so skipping
    /// the call below them changes no bit (exp is monotonic).
    #[test]
    fn exp_is_zero_below_the_shortcut() {
        assert_eq!(f32::EXP_ZERO_BELOW.exp().to_bits(), 0);
        assert_eq!(f64::EXP_ZERO_BELOW.exp().to_bits(), 0);
    }
}
