// Philox4x32-10 (Salmon et al., Random123), the counter-based generator of SPEC section 7. The
// same function as src/bridge/random.rs: its u32 stream is bit-identical on every backend.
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

struct Params {
    len: u32,       // counters to draw: out gets 4 words each
    c1: u32,
    c2: u32,
    c3: u32,
    key: vec2<u32>,
    _pad: vec2<u32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;

// out[4i .. 4i+4] = philox(counter (i, c1, c2, c3), key): the raw stream, for tests.
@compute @workgroup_size(64)
fn philox_stream(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (i >= p.len) {
        return;
    }
    let r = philox4x32_10(vec4<u32>(i, p.c1, p.c2, p.c3), p.key);
    out[4u * i] = r.x;
    out[4u * i + 1u] = r.y;
    out[4u * i + 2u] = r.z;
    out[4u * i + 3u] = r.w;
}
