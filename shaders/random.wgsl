// Raw streams of the sampler's generator (shaders/philox.wgsl), for the tests that hold the
// backends to the same numbers.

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

@group(0) @binding(2) var<storage, read_write> normals: array<f32>;

// out[4i .. 4i+4] = philox(counter (i, c1, c2, c3), key); normals[i] = normal(same counter).
@compute @workgroup_size(64)
fn streams(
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
    normals[i] = normal(vec4<u32>(i, p.c1, p.c2, p.c3), p.key);
}
