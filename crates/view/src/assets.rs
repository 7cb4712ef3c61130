//! The page and the scripts it loads, embedded in the binary so that the viewer needs no
//! network and no npm at run time. Vendored (with their licences beside them in
//! `assets/vendor/`): three.js 0.180.0 (`build/three.module.min.js`, `build/three.core.min.js`,
//! `examples/jsm/controls/OrbitControls.js`, `examples/jsm/postprocessing/Pass.js`) and
//! `@sparkjsdev/spark` 2.2.0 (`dist/spark.module.min.js`), both MIT, from the npm registry.

/// The page.
pub const INDEX_HTML: &str = include_str!("../assets/index.html");

/// Every other embedded file by its URL path.
const ASSETS: &[(&str, &[u8])] = &[
    ("/viewer.js", include_bytes!("../assets/viewer.js")),
    ("/medium.js", include_bytes!("../assets/medium.js")),
    (
        "/vendor/three/three.module.min.js",
        include_bytes!("../assets/vendor/three/three.module.min.js"),
    ),
    (
        "/vendor/three/three.core.min.js",
        include_bytes!("../assets/vendor/three/three.core.min.js"),
    ),
    (
        "/vendor/three/addons/controls/OrbitControls.js",
        include_bytes!("../assets/vendor/three/addons/controls/OrbitControls.js"),
    ),
    (
        "/vendor/three/addons/postprocessing/Pass.js",
        include_bytes!("../assets/vendor/three/addons/postprocessing/Pass.js"),
    ),
    (
        "/vendor/spark/spark.module.min.js",
        include_bytes!("../assets/vendor/spark/spark.module.min.js"),
    ),
    (
        "/vendor/three/LICENSE",
        include_bytes!("../assets/vendor/three/LICENSE"),
    ),
    (
        "/vendor/spark/LICENSE",
        include_bytes!("../assets/vendor/spark/LICENSE"),
    ),
];

/// The embedded file served at `path`, if any.
pub fn asset(path: &str) -> Option<&'static [u8]> {
    ASSETS.iter().find(|(p, _)| *p == path).map(|(_, b)| *b)
}
