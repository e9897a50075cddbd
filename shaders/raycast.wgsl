// Raycasting a truncated signed-distance volume (perception v3; `shaders/tsdf.wgsl` builds it
// and says how it is laid out; `src/perception/tsdf.rs` is the native twin).
//
// `render`: one invocation a listed pixel (all of a stage's, or only those the caller reads). The volume is sampled (trilinear; a sample is unknown unless
// its eight voxels all hold weight) at the pixel's measured depth d; from there the ray is
// followed forward where the distance is positive, back where it is not, in steps of
// max(voxel / 2, |distance| / 2), until the sign changes within the truncation distance of d.
// That bracket is refined by one step of regula falsi. The pixel's depth becomes the
// crossing's: the fused surface nearest to what it measured (0 where there is none in reach,
// or the ray meets unknown voxels first), and its colour the volume's there.

struct Params {
    pixels: u32,       // listed pixels of this chunk
    _pad2: u32,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    voxel: f32,
    inv_voxel: f32,
    truncation: f32,
    shift: u32,        // 32 - log2(table slots)
    origin: vec3<i32>, // smallest block coordinates
    mask: u32,         // table slots - 1
    max_range: f32,    // depths beyond it are not fused
    colour: u32,       // 1: read the colour at the crossing too
    _pad0: u32,
    _pad1: u32,
}

const STEPS: u32 = 256u;
const REFINE: u32 = 1u;

// The camera point of pixel (u, v) at depth d, as `shaders/fuse.wgsl` has it.
fn camera_point(u: u32, v: u32, d: f32) -> vec3<f32> {
    return vec3<f32>((f32(u) + 0.5 - pr.cx) / pr.fx * d, -((f32(v) + 0.5 - pr.cy) / pr.fy) * d, d);
}

@group(0) @binding(0) var<uniform> pr: Params;
@group(0) @binding(1) var<storage, read> index: array<u32>;             // this chunk's pixels
@group(0) @binding(2) var<storage, read> raw: array<f32>;               // and their depths
@group(0) @binding(3) var<storage, read> cam_to_world: array<vec4<f32>>; // [F, 3] rows, all
@group(0) @binding(4) var<storage, read> table: array<u32>;             // (key, block) pairs
@group(0) @binding(5) var<storage, read> volume: array<vec2<f32>>;      // all voxels
@group(0) @binding(6) var<storage, read> volume_rgb: array<u32>;
@group(0) @binding(7) var<storage, read_write> depth_out: array<f32>;   // this chunk's
@group(0) @binding(8) var<storage, read_write> rgb_out: array<u32>;

// The voxel index of integer voxel coordinates g, or NONE outside the allocated blocks.
fn voxel_at(g: vec3<i32>) -> u32 {
    let r = (g >> vec3<u32>(3u)) - pr.origin;
    if (any(r < vec3<i32>(0)) || any(r >= vec3<i32>(1024))) {
        return NONE;
    }
    let key = u32(r.x) | (u32(r.y) << 10u) | (u32(r.z) << 20u);
    var h = (key * 0x9e3779b1u) >> pr.shift;
    for (var probe = 0u; probe <= pr.mask; probe++) {
        let k = table[2u * h];
        if (k == key) {
            let l = g & vec3<i32>(7);
            return table[2u * h + 1u] * BLOCK_VOXELS + u32(l.x + 8 * l.y + 64 * l.z);
        }
        if (k == EMPTY) {
            return NONE;
        }
        h = (h + 1u) & pr.mask;
    }
    return NONE;
}

struct Sample {
    known: bool,
    sdf: f32,
    rgb: vec3<f32>,
}

// The trilinear sample at world point x (`want_rgb`: its colour too).
fn sample(x: vec3<f32>, want_rgb: bool) -> Sample {
    var out = Sample(false, 0.0, vec3<f32>(0.0));
    let q = x * pr.inv_voxel - 0.5;
    let q0 = floor(q);
    let t = q - q0;
    let g0 = vec3<i32>(q0);
    for (var c = 0u; c < 8u; c++) {
        let o = vec3<u32>(c & 1u, (c >> 1u) & 1u, c >> 2u);
        let k = voxel_at(g0 + vec3<i32>(o));
        if (k == NONE) {
            return out;
        }
        let v = volume[k];
        if (!(v.y > 0.0)) {
            return out;
        }
        let w3 = select(vec3<f32>(1.0) - t, t, o == vec3<u32>(1u));
        let w = w3.x * w3.y * w3.z;
        out.sdf += w * v.x;
        if (want_rgb) {
            out.rgb += w * unpack(volume_rgb[k]);
        }
    }
    out.known = true;
    return out;
}

fn world(f: u32, c: vec3<f32>) -> vec3<f32> {
    let h = vec4<f32>(c, 1.0);
    return vec3<f32>(dot(cam_to_world[f * 3u], h), dot(cam_to_world[f * 3u + 1u], h), dot(cam_to_world[f * 3u + 2u], h));
}

// Regula falsi on a bracket (za, sa > 0) .. (zb, sb <= 0) along the ray; the crossing's depth.
fn refine(origin: vec3<f32>, ray: vec3<f32>, za: f32, sa: f32, zb: f32, sb: f32) -> f32 {
    var a = za;
    var fa = sa;
    var b = zb;
    var fb = sb;
    for (var r = 0u; r < REFINE; r++) {
        let m = a + (b - a) * fa / (fa - fb);
        let sm = sample(origin + ray * m, false);
        if (!sm.known) {
            break;
        }
        if (sm.sdf > 0.0) {
            a = m;
            fa = sm.sdf;
        } else {
            b = m;
            fb = sm.sdf;
        }
    }
    return a + (b - a) * fa / (fa - fb);
}

@compute @workgroup_size(256)
fn render(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if (i >= pr.pixels) {
        return;
    }
    let hw = pr.width * pr.height;
    let pixel = index[i]; // frame-major
    let f = pixel / hw;
    let u = (pixel % hw) % pr.width;
    let v = (pixel % hw) / pr.width;
    let d = raw[i];
    depth_out[i] = 0.0;
    rgb_out[i] = 0u;
    if (!(d == d && d > 0.0 && d <= pr.max_range)) {
        return;
    }
    // A unit step in depth moves the sample by the ray at depth 1.
    let origin = world(f, vec3<f32>(0.0));
    let ray = world(f, camera_point(u, v, 1.0)) - origin;
    let half = 0.5 * pr.voxel;
    let s0 = sample(origin + ray * d, false);
    if (!s0.known) {
        return;
    }
    // In front of the surface (s > 0): step on along the ray; behind it: step back.
    let forward = s0.sdf > 0.0;
    var z = d;
    var s = s0.sdf;
    var hit = -1.0;
    for (var step = 0u; step < STEPS; step++) {
        let next = select(z - max(half, -0.5 * s), z + max(half, 0.5 * s), forward);
        if (abs(next - d) > pr.truncation) {
            break;
        }
        let n = sample(origin + ray * next, false);
        if (!n.known) {
            break;
        }
        if (forward && n.sdf <= 0.0) {
            hit = refine(origin, ray, z, s, next, n.sdf);
            break;
        }
        if (!forward && n.sdf > 0.0) {
            hit = refine(origin, ray, next, n.sdf, z, s);
            break;
        }
        z = next;
        s = n.sdf;
    }
    if (hit > 0.0) {
        let c = sample(origin + ray * hit, pr.colour != 0u);
        if (c.known) {
            depth_out[i] = hit;
            rgb_out[i] = pack(c.rgb);
        }
    }
}
