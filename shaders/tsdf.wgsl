// Fusion into a truncated signed-distance volume (perception v3; `src/perception/tsdf.rs` is
// the native twin and says what the host prepares).
//
// The volume is sparse: blocks of 8 x 8 x 8 voxels allocated where some frame saw a surface
// within the truncation distance (and a voxel). Voxel g (integer world coordinates) has its centre at
// (g + 1/2) * voxel; block b = g >> 3 holds voxel g at local index (g & 7) in x + 8 y + 64 z
// order. A block is found through an open-addressing table of (key, block) pairs, key = the
// block's coordinates less `origin`, 10 bits an axis, hashed by Fibonacci multiplication with
// linear probing; the host leaves at least half the table empty, so every probe ends.
//
// `integrate`: one invocation a voxel. For each frame that allocated its block (ascending), the
// voxel's centre is projected into the frame; the pixel's depth d gives the projective signed
// distance s = d - z, skipped below -truncation and clamped above +truncation. The host gives
// each pixel its weight beside its depth (cos(viewing angle) / d^2, 0 for an invalid depth).
// Distance and colour are weighted means; the voxel keeps the sum of weights.
//
// `shaders/raycast.wgsl` reads the volume back along each pixel's ray.

struct Params {
    blocks: u32,       // blocks of this chunk
    first: u32,        // index of the chunk's first block
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    voxel: f32,
    truncation: f32,
    _pad0: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> pi: Params;
@group(0) @binding(1) var<storage, read> blocks: array<vec4<i32>>;       // this chunk's
@group(0) @binding(2) var<storage, read> offsets: array<u32>;            // [blocks + 1], all
@group(0) @binding(3) var<storage, read> block_frames: array<u32>;
@group(0) @binding(4) var<storage, read> samples: array<vec2<f32>>;      // [F, H, W] (depth, weight)
@group(0) @binding(5) var<storage, read> rgb: array<u32>;                // [F, H, W]
@group(0) @binding(6) var<storage, read> world_to_cam: array<vec4<f32>>; // [F, 3] rows
@group(0) @binding(7) var<storage, read_write> tsdf: array<vec2<f32>>;   // this chunk's voxels
@group(0) @binding(8) var<storage, read_write> colour: array<u32>;

@compute @workgroup_size(256)
fn integrate(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if (i >= pi.blocks * BLOCK_VOXELS) {
        return;
    }
    let b = i / BLOCK_VOXELS;
    let l = i % BLOCK_VOXELS;
    let g = blocks[b].xyz * 8 + vec3<i32>(i32(l & 7u), i32((l >> 3u) & 7u), i32(l >> 6u));
    let centre = vec4<f32>((vec3<f32>(g) + 0.5) * pi.voxel, 1.0);
    var sdf = 0.0;
    var weight = 0.0;
    var col = vec3<f32>(0.0);
    let hw = pi.width * pi.height;
    for (var j = offsets[pi.first + b]; j < offsets[pi.first + b + 1u]; j++) {
        let f = block_frames[j];
        let z = dot(world_to_cam[f * 3u + 2u], centre);
        if (z <= 0.0) {
            continue;
        }
        let u = pi.fx * dot(world_to_cam[f * 3u], centre) / z + pi.cx;
        let v = pi.cy - pi.fy * dot(world_to_cam[f * 3u + 1u], centre) / z;
        if (u < 0.0 || v < 0.0 || u >= f32(pi.width) || v >= f32(pi.height)) {
            continue;
        }
        let px = f * hw + u32(v) * pi.width + u32(u);
        let dw = samples[px];
        let s = dw.x - z;
        if (!(dw.y > 0.0) || s < -pi.truncation) {
            continue;
        }
        sdf += min(s, pi.truncation) * dw.y;
        col += unpack(rgb[px]) * dw.y;
        weight += dw.y;
    }
    if (weight > 0.0) {
        sdf = sdf / weight;
        col = col / weight;
    }
    tsdf[i] = vec2<f32>(sdf, weight);
    colour[i] = pack(col);
}
