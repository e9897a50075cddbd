// Voxel differencing (SPEC section 4) on one dense grid over both stages' bounds.
//   Voxel of point x: floor(x * inv_voxel) - origin, linear index (ix * ny + iy) * nz + iz; the
//   grid has a one-voxel margin, so every neighbour of a point's voxel is inside it.
//   occupy:     sets the bit of every valid point's voxel.
//   difference: a valid point of stage A is changed when no bit of stage B is set in its voxel
//               or the 26 around it, and some frame of B projects the point inside its image
//               with a measured depth beyond the point's depth by more than `margin` (B saw the
//               place free). Changed points are appended to `changed` as (x, y, z, bitcast
//               pixel index); `counter` counts them (the host sorts by index).

struct Params {
    points: u32,       // points of this chunk
    first: u32,        // pixel index of the chunk's first point
    frames: u32,       // frames of stage B (difference)
    capacity: u32,     // rows of `changed`
    origin: vec3<i32>,
    _pad0: u32,
    dims: vec3<u32>,
    _pad1: u32,
    inv_voxel: f32,
    margin: f32,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

@group(0) @binding(0) var<uniform> p: Params;

fn voxel_of(x: vec3<f32>) -> vec3<i32> {
    return vec3<i32>(floor(x * p.inv_voxel)) - p.origin;
}

fn linear(v: vec3<i32>) -> u32 {
    let u = vec3<u32>(v);
    return (u.x * p.dims.y + u.y) * p.dims.z + u.z;
}

fn flat_id(lid: u32, wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> bits: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read> depth_b: array<f32>;
@group(0) @binding(4) var<storage, read> world_to_cam_b: array<vec4<f32>>;  // [F, 3] rows
@group(0) @binding(5) var<storage, read_write> changed: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> counter: atomic<u32>;

@compute @workgroup_size(256)
fn occupy(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_id(lid, wid, nwg);
    if (i >= p.points) {
        return;
    }
    let x = points[i];
    if (x.w == 0.0) {
        return;
    }
    let l = linear(voxel_of(x.xyz));
    atomicOr(&bits[l >> 5u], 1u << (l & 31u));
}

fn occupied(v: vec3<i32>) -> bool {
    let l = linear(v);
    return (atomicLoad(&bits[l >> 5u]) & (1u << (l & 31u))) != 0u;
}

fn seen_free(x: vec3<f32>) -> bool {
    let c = vec4<f32>(x, 1.0);
    for (var f = 0u; f < p.frames; f++) {
        let z = dot(world_to_cam_b[f * 3u + 2u], c);
        if (z <= 0.0) {
            continue;
        }
        let u = p.fx * dot(world_to_cam_b[f * 3u], c) / z + p.cx;
        let v = p.cy - p.fy * dot(world_to_cam_b[f * 3u + 1u], c) / z;
        if (u < 0.0 || v < 0.0 || u >= f32(p.width) || v >= f32(p.height)) {
            continue;
        }
        let d = depth_b[(f * p.height + u32(v)) * p.width + u32(u)];
        if (d == d && d > 0.0 && d > z + p.margin) {
            return true;
        }
    }
    return false;
}

@compute @workgroup_size(256)
fn difference(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_id(lid, wid, nwg);
    if (i >= p.points) {
        return;
    }
    let x = points[i];
    if (x.w == 0.0) {
        return;
    }
    let v = voxel_of(x.xyz);
    for (var dx = -1; dx <= 1; dx++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dz = -1; dz <= 1; dz++) {
                if (occupied(v + vec3<i32>(dx, dy, dz))) {
                    return;
                }
            }
        }
    }
    if (!seen_free(x.xyz)) {
        return;
    }
    let slot = atomicAdd(&counter, 1u);
    if (slot < p.capacity) {
        changed[slot] = vec4<f32>(x.xyz, bitcast<f32>(p.first + i));
    }
}
