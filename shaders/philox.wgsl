// Noise of the bridge sampler (SPEC section 7), prepended to the kernels that draw it; the same
// functions as src/rng.rs.
//
// Philox4x32-10 (Salmon et al., Random123): its u32 stream is bit-identical on every backend.
// WGSL has no 64-bit integers, so the 32x32 -> 64 multiply is built from 16-bit halves.

fn mulhilo(a: u32, b: u32) -> vec2<u32> {
    let a_lo = a & 0xffffu;
    let a_hi = a >> 16u;
    let b_lo = b & 0xffffu;
    let b_hi = b >> 16u;
    let ll = a_lo * b_lo;
    let hl = a_hi * b_lo;
    let lh = a_lo * b_hi;
    // Cannot overflow: (2^16 - 1)^2 + 2 (2^16 - 1) < 2^32.
    let cross = (ll >> 16u) + (hl & 0xffffu) + lh;
    let hi = a_hi * b_hi + (hl >> 16u) + (cross >> 16u);
    return vec2<u32>(hi, a * b);
}

fn philox4x32_10(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var round = 0u; round < 10u; round++) {
        let p0 = mulhilo(0xD2511F53u, c.x);
        let p1 = mulhilo(0xCD9E8D57u, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
        k += vec2<u32>(0x9E3779B9u, 0xBB67AE85u);
    }
    return c;
}

// Uniform in (0, 1) from the top 24 bits: (x >> 8) 2^-24 + 2^-25.
fn uniform01(x: u32) -> f32 {
    return f32(x >> 8u) * 5.9604645e-8 + 2.9802322e-8;
}

// ln(u) for u > 0 without the builtin: u = 2^e m with m in [sqrt(1/2), sqrt(2)), then
// ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, by its series to s^9 (next term < 4e-10).
fn ln_poly(u: f32) -> f32 {
    let bits = bitcast<u32>(u);
    var e = f32(i32(bits >> 23u) - 127);
    var m = bitcast<f32>((bits & 0x007fffffu) | 0x3f800000u);
    if (m > 1.41421356) {
        m = m * 0.5;
        e = e + 1.0;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let series = s * (2.0 + s2 * (0.66666667 + s2 * (0.4 + s2 * (0.28571429 + s2 * 0.22222222))));
    return e * 0.69314718 + series;
}

// cos(2 pi u) without the builtin: reduce to a in [0, 1/4] by symmetry, then the Taylor series
// of cos(2 pi a) to x^12 (x <= pi/2, next term < 1e-11).
fn cos_2pi_poly(u: f32) -> f32 {
    var a = abs(u - floor(u + 0.5));
    var sign = 1.0;
    if (a > 0.25) {
        a = 0.5 - a;
        sign = -1.0;
    }
    let x = a * 6.2831853;
    let x2 = x * x;
    let c = 1.0 + x2 * (-0.5 + x2 * (0.041666668 + x2 * (-0.0013888889 + x2 * (2.4801587e-5
        + x2 * (-2.7557319e-7 + x2 * 2.0876757e-9)))));
    return sign * c;
}

// The standard normal of counter c under key k (Box-Muller on the first two words).
fn normal(c: vec4<u32>, k: vec2<u32>) -> f32 {
    let r = philox4x32_10(c, k);
    return sqrt(-2.0 * ln_poly(uniform01(r.x))) * cos_2pi_poly(uniform01(r.y));
}
