//! The `gym` robot on gym-pusht (PyPI), built from TOML, with and without
//! rendering, against the robot suite.
use vadf_api::testing::{conformance::robot, fixtures};
use vadf_api::Registry;
// linked, so its plugin is registered
use vadf_gym as _;

#[test]
fn gym_pusht_conforms() {
    let python = std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into());
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(5, 2, 16)).with_key("robot");
    // gym-pusht draws the action marker with thickness int(size / 96): keep both sides >= 96.
    for extra in [
        "",
        "render = true\nkwargs = { obs_type = \"state\", visualization_width = 128, visualization_height = 96 }",
    ] {
        let table = format!(
            "kind = \"gym\"\npython = {python:?}\nenv_id = \"gym_pusht/PushT-v0\"\nmax_steps = 20\n{extra}"
        )
        .parse()
        .unwrap();
        let mut r = reg.build_robot(&ctx, &table).unwrap();
        robot::assert_conforms(r.as_mut(), 3);
    }
}
