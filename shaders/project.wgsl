// Differencing, version 2 (SPEC section 4): each point of stage A is judged by what stage B
// observed at its place, projected into B's frames; no voxel occupancy test.
//   A valid point x of A at camera depth z in a frame of B, margin m(z) = margin +
//   margin_per_metre z (the host folds the depth noise into `margin`):
//   - seen through: in some frame of B (every `stride`-th, a bound on the work) the 3x3 pixels around x's projection all hold valid
//     depths beyond z + m (the window keeps silhouette edges, where one pixel sees past an
//     edge, out) -> changed;
//   - in the frame of B nearest to x's own frame (`nearest`, chosen on the host: identical
//     trajectories make it the same pose), when B saw the same place (window pixels within m
//     of z): unchanged if one of them has x's colour (rgb distance <= colour), else changed by
//     colour (a flat object on a table, or the table it revealed).
//   Changed points are appended as two rows: (x, y, z, bitcast pixel index) and (gap, 0, 0, 0),
//   gap being the mean depth of B's same-place pixels minus z for a colour change (an object
//   lying on a surface has gap > 0, the surface it revealed gap < 0) and 1e30 for seen through;
//   `counter` counts them (the host sorts by pixel index).

struct Params {
    points: u32,       // points of this chunk
    first: u32,        // pixel index of the chunk's first point
    frames: u32,       // frames of stage B
    capacity: u32,     // points `changed` holds
    width: u32,        // of B's frames
    height: u32,
    pixels_a: u32,     // pixels of one frame of A: a point's frame is its pixel index / pixels_a
    stride: u32,       // the frames of B tested for seen-through: every stride-th
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    margin: f32,
    margin_per_metre: f32,
    colour: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;          // A, this chunk
@group(0) @binding(2) var<storage, read> rgb_a: array<u32>;                 // A, r | g << 8 | b << 16
@group(0) @binding(3) var<storage, read> depth_b: array<f32>;               // [F, H, W]
@group(0) @binding(4) var<storage, read> rgb_b: array<u32>;                 // [F, H, W]
@group(0) @binding(5) var<storage, read> world_to_cam_b: array<vec4<f32>>;  // [F, 3] rows
@group(0) @binding(6) var<storage, read> nearest: array<u32>;               // per frame of A
@group(0) @binding(7) var<storage, read_write> changed: array<vec4<f32>>;   // 2 rows a point
@group(0) @binding(8) var<storage, read_write> counter: atomic<u32>;

const SEEN_THROUGH: f32 = 1e30;

fn flat_id(lid: u32, wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

fn unpack(c: u32) -> vec3<f32> {
    return vec3<f32>(f32(c & 255u), f32((c >> 8u) & 255u), f32((c >> 16u) & 255u)) / 255.0;
}

fn colour_distance(a: vec3<f32>, b: vec3<f32>) -> f32 {
    let d = a - b;
    return sqrt(d.x * d.x + d.y * d.y + d.z * d.z);
}

struct Look {
    through: bool,  // every window pixel valid and beyond z + m
    same: bool,     // some window pixel within m of z has the point's colour
    band: u32,      // window pixels within m of z
    gap: f32,       // the sum of their depths minus z
}

// Where frame f of B sees c: its camera depth and pixel, if in front and inside.
struct Seen {
    inside: bool,
    z: f32,
    iu: i32,
    iv: i32,
}

fn seen_at(f: u32, c: vec4<f32>) -> Seen {
    var out = Seen(false, 0.0, 0, 0);
    let z = dot(world_to_cam_b[f * 3u + 2u], c);
    if (z <= 0.0) {
        return out;
    }
    let u = p.fx * dot(world_to_cam_b[f * 3u], c) / z + p.cx;
    let v = p.cy - p.fy * dot(world_to_cam_b[f * 3u + 1u], c) / z;
    if (u < 0.0 || v < 0.0 || u >= f32(p.width) || v >= f32(p.height)) {
        return out;
    }
    return Seen(true, z, i32(u), i32(v));
}

// What frame f of B shows around the projection of c.
fn look(f: u32, c: vec4<f32>, colour_a: vec3<f32>) -> Look {
    var out = Look(false, false, 0u, 0.0);
    let seen = seen_at(f, c);
    if (!seen.inside) {
        return out;
    }
    let z = seen.z;
    let m = p.margin + p.margin_per_metre * z;
    let iu = seen.iu;
    let iv = seen.iv;
    var through = true;
    for (var dv = -1; dv <= 1; dv++) {
        for (var du = -1; du <= 1; du++) {
            let pu = u32(clamp(iu + du, 0, i32(p.width) - 1));
            let pv = u32(clamp(iv + dv, 0, i32(p.height) - 1));
            let px = (f * p.height + pv) * p.width + pu;
            let d = depth_b[px];
            let valid = d == d && d > 0.0 && d <= 3.4028235e38;
            through = through && valid && d > z + m;
            if (valid && abs(d - z) <= m) {
                out.band += 1u;
                out.gap += d - z;
                if (colour_distance(unpack(rgb_b[px]), colour_a) <= p.colour) {
                    out.same = true;
                }
            }
        }
    }
    out.through = through;
    return out;
}

// look(f, c, _).through alone: the centre pixel first (it rejects most frames that see the
// point at all), and the first pixel not beyond the point ends the test.
fn seen_through(f: u32, c: vec4<f32>) -> bool {
    let seen = seen_at(f, c);
    if (!seen.inside) {
        return false;
    }
    let z = seen.z;
    let beyond = z + (p.margin + p.margin_per_metre * z);
    let iu = seen.iu;
    let iv = seen.iv;
    for (var k = 0; k < 9; k++) {
        // The centre (k = 0) first, then the eight around it.
        let j = (k + 4) % 9;
        let pu = u32(clamp(iu + j % 3 - 1, 0, i32(p.width) - 1));
        let pv = u32(clamp(iv + j / 3 - 1, 0, i32(p.height) - 1));
        let d = depth_b[(f * p.height + pv) * p.width + pu];
        let valid = d == d && d > 0.0 && d <= 3.4028235e38;
        if (!(valid && d > beyond)) {
            return false;
        }
    }
    return true;
}

fn emit(x: vec3<f32>, pixel: u32, gap: f32) {
    let slot = atomicAdd(&counter, 1u);
    if (slot < p.capacity) {
        changed[2u * slot] = vec4<f32>(x, bitcast<f32>(pixel));
        changed[2u * slot + 1u] = vec4<f32>(gap, 0.0, 0.0, 0.0);
    }
}

@compute @workgroup_size(256)
fn project(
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
    let pixel = p.first + i;
    let c = vec4<f32>(x.xyz, 1.0);
    let colour_a = unpack(rgb_a[pixel]);
    let near = nearest[pixel / p.pixels_a];
    if (near < p.frames) {
        let l = look(near, c, colour_a);
        if (l.through) {
            emit(x.xyz, pixel, SEEN_THROUGH);
            return;
        }
        if (l.same) {
            return;
        }
        if (l.band > 0u) {
            emit(x.xyz, pixel, l.gap / f32(l.band));
            return;
        }
    }
    for (var f = 0u; f < p.frames; f += p.stride) {
        if (f != near && seen_through(f, c)) {
            emit(x.xyz, pixel, SEEN_THROUGH);
            return;
        }
    }
}
