// Linear layer y = x W^T + b, optionally followed by GELU (fused in the epilogue).
//   x [m, k], W [n, k] (PyTorch's layout), b [n], y [m, n]; row-major f32.
//
// Tiled: a workgroup of 16x16 threads computes a 64x64 tile of y, each thread a 4x4 block, over
// k in slices of 16 staged in workgroup memory (2 x 4 KiB). Tiles at the edges are padded with
// zeros on load and masked on store, so any m, n, k work.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // bit 0: add the bias; bit 1: apply GELU.
    flags: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const TILE: u32 = 64u;
const TILE_K: u32 = 16u;
const THREADS: u32 = 256u;

// [TILE_K][TILE / 4]: slice kk of the tile's rows (xs) or columns (ws), four per vec4.
var<workgroup> xs: array<vec4<f32>, 256>;
var<workgroup> ws: array<vec4<f32>, 256>;

@compute @workgroup_size(16, 16)
fn linear(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let row0 = wid.y * TILE;
    let col0 = wid.x * TILE;
    let t = lid.y * 16u + lid.x;
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += TILE_K) {
        // 64 x 16 elements per operand, 4 per thread; consecutive threads read consecutive k.
        for (var e = 0u; e < 4u; e++) {
            let idx = t + e * THREADS;
            let r = idx / TILE_K;
            let c = idx % TILE_K;
            let gk = k0 + c;
            var xv = 0.0;
            if (row0 + r < p.m && gk < p.k) {
                xv = x[(row0 + r) * p.k + gk];
            }
            var wv = 0.0;
            if (col0 + r < p.n && gk < p.k) {
                wv = w[(col0 + r) * p.k + gk];
            }
            xs[c * 16u + r / 4u][r % 4u] = xv;
            ws[c * 16u + r / 4u][r % 4u] = wv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk++) {
            let a = xs[kk * 16u + lid.y];
            let b = ws[kk * 16u + lid.x];
            acc[0] = fma(vec4<f32>(a.x), b, acc[0]);
            acc[1] = fma(vec4<f32>(a.y), b, acc[1]);
            acc[2] = fma(vec4<f32>(a.z), b, acc[2]);
            acc[3] = fma(vec4<f32>(a.w), b, acc[3]);
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + lid.y * 4u + i;
        if (r >= p.m) {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x * 4u + j;
            if (c < p.n) {
                var v = acc[i][j];
                if ((p.flags & 1u) != 0u) {
                    v += bias[c];
                }
                if ((p.flags & 2u) != 0u) {
                    v = gelu(v);
                }
                y[r * p.n + c] = v;
            }
        }
    }
}
