"""A cached robosuite MJCF names its assets by the absolute paths of the install that wrote it:
build.relocate_robosuite_assets points the missing ones into this machine's robosuite."""

from gsrl_jax.sim import build


def _xml(*paths):
    meshes = "".join(f'<mesh name="m{i}" file="{p}"/>' for i, p in enumerate(paths))
    return f"<mujoco><asset>{meshes}</asset></mujoco>"


def test_missing_paths_move_into_this_robosuite(tmp_path):
    here = tmp_path / "site" / "robosuite"
    (here / "models/assets/objects/meshes").mkdir(parents=True)
    (here / "models/assets/objects/meshes/milk.stl").write_bytes(b"solid")
    elsewhere = "/nowhere/checkout/.venv/lib/python3.11/site-packages/robosuite/models/assets/objects/meshes/milk.stl"
    out = build.relocate_robosuite_assets(_xml(elsewhere), str(here))
    assert f'file="{here}/models/assets/objects/meshes/milk.stl"' in out
    assert "/nowhere/" not in out


def test_existing_relative_and_foreign_paths_are_kept(tmp_path):
    here = tmp_path / "robosuite"
    here.mkdir()
    existing = tmp_path / "other" / "robosuite" / "a.stl"
    existing.parent.mkdir(parents=True)
    existing.write_bytes(b"solid")
    kept = [str(existing), "meshes/relative.stl", "/nowhere/not_robosuite/b.stl"]
    xml = _xml(*kept)
    assert build.relocate_robosuite_assets(xml, str(here)) == xml


def test_the_innermost_robosuite_folder_is_the_package(tmp_path):
    # a checkout that itself lives under a folder named robosuite
    here = tmp_path / "robosuite"
    path = "/home/u/robosuite/venv/site-packages/robosuite/models/assets/x.png"
    out = build.relocate_robosuite_assets(_xml(path), str(here))
    assert f'file="{here}/models/assets/x.png"' in out
