// Rule v3's first step under depth noise (perception::denoise): each valid depth (finite, > 0)
// becomes the lower median of the valid depths within `radius` pixels of it in its frame (a
// square window cut at the frame's border); an invalid depth is copied. A median is one of its
// inputs, so the result is the native twin's bit for bit.
//   pixel i = (f * H + v) * W + u; one invocation a pixel.

struct Params {
    frames: u32,    // frames of this chunk
    width: u32,
    height: u32,
    radius: u32,    // at most 3: the window holds at most 49 depths
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

fn valid(d: f32) -> bool {
    // d == d rejects NaN; the bound rejects inf.
    return d == d && d > 0.0 && d <= 3.4028235e38;
}

@compute @workgroup_size(256)
fn median(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    let hw = p.width * p.height;
    if (i >= p.frames * hw) {
        return;
    }
    let d = depth[i];
    if (!valid(d)) {
        out[i] = d;
        return;
    }
    let base = (i / hw) * hw;
    let u = (i % hw) % p.width;
    let v = (i % hw) / p.width;
    let r = min(p.radius, 3u);
    let x0 = select(0u, u - r, u >= r);
    let y0 = select(0u, v - r, v >= r);
    let x1 = min(u + r + 1u, p.width);
    let y1 = min(v + r + 1u, p.height);
    // The window's valid depths, kept sorted by insertion.
    var w: array<f32, 49>;
    var n = 0u;
    for (var y = y0; y < y1; y++) {
        for (var x = x0; x < x1; x++) {
            let q = depth[base + y * p.width + x];
            if (valid(q)) {
                var k = n;
                while (k > 0u && w[k - 1u] > q) {
                    w[k] = w[k - 1u];
                    k--;
                }
                w[k] = q;
                n++;
            }
        }
    }
    out[i] = w[(n - 1u) / 2u];
}
