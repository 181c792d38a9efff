import pytest

from skyherd.sim.scenario import ScenarioError, World, builtin_names, load, parse

GOOD = """
name = "t"
[robots]
poses = [[0.0, 0.0, 0.0], [2.0, 0.0, 90.0]]
[target]
world_points = [[0.0, 1.0], [3.0, 1.0]]
camera = { x = 0.0, y = 0.0, height_m = 20.0 }
"""


def test_builtins_load_with_expected_sizes():
    assert builtin_names() == ["fig5", "fig6", "square20"]
    sizes = {name: World.from_scenario(load(name)).n for name in builtin_names()}
    assert sizes == {"fig5": 4, "fig6": 6, "square20": 20}
    fig5 = load("fig5")
    assert sorted(map(tuple, fig5.target.world_points)) == [(-10, -8), (-10, -3), (-5, -8), (-5, -3)]
    assert fig5.trajectory.kind == "circle" and load("fig6").trajectory.kind == "spiral"


def test_minimal_file_takes_defaults():
    sc = parse(GOOD.encode(), "t.toml")
    assert sc.controller.k_v == 0.5 and sc.avoidance.enabled


@pytest.mark.parametrize("edit, key, words", [
    ("[camera]\nheigth_m = 3.0\n", "camera.heigth_m", "unknown key"),
    ("[controller]\nk_v = \"fast\"\n", "controller.k_v", "expected `float`"),
    ("[camera]\nheight_m = -1.0\n", "camera.height_m", "> 0"),
    ("[controller]\nk_v = 2.0\nk_omega = 1.0\n", "controller.k_omega", "must exceed"),
    ("[trajectory]\nkind = \"zigzag\"\n", "trajectory.kind", "Invalid enum"),
    ("[noise]\ndropout = 1.5\n", "noise.dropout", "< 1"),
    ("[avoidance]\ninfluence_m = 0.5\nsafety_radius_m = 0.8\n", "avoidance.influence_m", "must exceed"),
])
def test_errors_name_file_key_and_expectation(edit, key, words):
    with pytest.raises(ScenarioError) as err:
        parse((GOOD + edit).encode(), "my.toml")
    msg = str(err.value)
    assert msg.startswith("my.toml:") and key in msg and words in msg, msg


def test_unknown_key_lists_the_allowed_ones():
    with pytest.raises(ScenarioError, match=r"expected one of: .*height_m"):
        parse((GOOD + "[camera]\nheigth_m = 3.0\n").encode(), "my.toml")


def test_structural_errors():
    with pytest.raises(ScenarioError, match="2 points but there are 3 robots"):
        parse(GOOD.replace("[2.0, 0.0, 90.0]", "[2.0, 0.0, 90.0], [1.0, 1.0, 0.0]").encode(), "x.toml")
    with pytest.raises(ScenarioError, match="outside the camera's view"):
        parse(GOOD.replace("[2.0, 0.0, 90.0]", "[200.0, 0.0, 90.0]").encode(), "x.toml")
    with pytest.raises(ScenarioError, match="missing required key `robots`"):
        parse(b'name = "x"\n[target]\nimage_points_px = [[1.0, 2.0]]\nheight_m = 3.0\n', "x.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        parse(b"name = ", "x.toml")
    with pytest.raises(ScenarioError, match="x.toml: key `robots.random`: could not place 2 robots"):
        parse(GOOD.replace("poses = [[0.0, 0.0, 0.0], [2.0, 0.0, 90.0]]",
                           "random = { count = 2, size_m = [0.5, 0.5], min_separation_m = 1.0 }").encode(), "x.toml")


def test_missing_scenario_lists_builtins(tmp_path):
    with pytest.raises(ScenarioError, match="fig5, fig6, square20"):
        load("nope")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load(tmp_path / "absent.toml")
    path = tmp_path / "mine.toml"
    path.write_text(GOOD)
    assert load(path).name == "t"
