// Shared by `shaders/tsdf.wgsl` and `shaders/raycast.wgsl`: the sparse volume's constants and
// the pixel helpers both kernels use (prepended to each; WGSL has no include).

const BLOCK_VOXELS: u32 = 512u;
const EMPTY: u32 = 0xffffffffu;
const NONE: u32 = 0xffffffffu;

fn unpack(c: u32) -> vec3<f32> {
    return vec3<f32>(f32(c & 255u), f32((c >> 8u) & 255u), f32((c >> 16u) & 255u)) / 255.0;
}

fn pack(c: vec3<f32>) -> u32 {
    let q = vec3<u32>(clamp(floor(c * 255.0 + 0.5), vec3<f32>(0.0), vec3<f32>(255.0)));
    return q.x | (q.y << 8u) | (q.z << 16u);
}

