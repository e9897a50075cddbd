//! Every WGSL program parses and validates with naga, and every file in shaders/ is used.

use unshuffle::shaders::{ALL, HELPERS};

#[test]
fn every_shader_parses_and_validates() {
    for shader in ALL {
        let module = naga::front::wgsl::parse_str(shader.source)
            .unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(shader.source)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::default(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {e:?}", shader.name));
    }
}

#[test]
fn every_file_in_shaders_is_a_program_or_a_helper() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        assert_eq!(path.extension().unwrap(), "wgsl", "{path:?}");
        assert!(
            ALL.iter().any(|s| s.name == stem) || HELPERS.contains(&stem.as_str()),
            "{path:?} is neither compiled nor listed as a helper"
        );
    }
}
