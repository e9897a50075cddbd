// Fusion (SPEC section 4): every depth pixel back-projected to a world point.
//   points[i] = (x, y, z, 1) for a valid depth (finite, > 0), (0, 0, 0, 0) otherwise, where
//   pixel i = (f * H + v) * W + u has camera point ((u + 1/2 - cx) / fx * d, -(v + 1/2 - cy) / fy * d, d)
//   and pose f (camera to world, rows 0..2 of the 4x4) takes it to the world.
//   bounds holds order-preserving keys of the valid points' min (0..3) and max (3..6); the
//   host clears it to (max key, min key) first.

struct Params {
    frames: u32,    // frames of this chunk
    width: u32,
    height: u32,
    _pad: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read> poses: array<vec4<f32>>;   // [F, 3] rows of the pose
@group(0) @binding(3) var<storage, read_write> points: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> bounds: array<atomic<u32>, 6>;

var<workgroup> wg_lo: array<atomic<u32>, 3>;
var<workgroup> wg_hi: array<atomic<u32>, 3>;

// f32 bits to a u32 whose unsigned order is the float order.
fn order_key(x: f32) -> u32 {
    let b = bitcast<u32>(x);
    if ((b & 0x80000000u) != 0u) {
        return ~b;
    }
    return b | 0x80000000u;
}

@compute @workgroup_size(256)
fn fuse(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    if (lid < 3u) {
        atomicStore(&wg_lo[lid], 0xffffffffu);
        atomicStore(&wg_hi[lid], 0u);
    }
    workgroupBarrier();
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    let hw = p.width * p.height;
    if (i < p.frames * hw) {
        let d = depth[i];
        var out = vec4<f32>(0.0);
        // d == d rejects NaN; the bound (the largest finite f32) rejects inf.
        if (d == d && d > 0.0 && d <= 3.4028235e38) {
            let f = i / hw;
            let u = (i % hw) % p.width;
            let v = (i % hw) / p.width;
            let x = (f32(u) + 0.5 - p.cx) / p.fx * d;
            let y = -((f32(v) + 0.5 - p.cy) / p.fy) * d;
            let c = vec4<f32>(x, y, d, 1.0);
            out = vec4<f32>(dot(poses[f * 3u], c), dot(poses[f * 3u + 1u], c), dot(poses[f * 3u + 2u], c), 1.0);
            for (var a = 0u; a < 3u; a++) {
                atomicMin(&wg_lo[a], order_key(out[a]));
                atomicMax(&wg_hi[a], order_key(out[a]));
            }
        }
        points[i] = out;
    }
    workgroupBarrier();
    if (lid < 3u) {
        let lo = atomicLoad(&wg_lo[lid]);
        let hi = atomicLoad(&wg_hi[lid]);
        if (lo <= hi) {
            atomicMin(&bounds[lid], lo);
            atomicMax(&bounds[3u + lid], hi);
        }
    }
}
