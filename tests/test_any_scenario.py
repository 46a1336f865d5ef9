"""A user's scenario goes through the exports: a three-obstacle task gives an MLP file with
three obstacles (checked in a fresh process, through the contract alone) and a MuJoCo model
with three cylinders."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco

from tests.conftest import SMALL_NETWORK, random_mlp_policy, run_python
from torchctrl.distill.network import export_mlp
from torchctrl.mujoco_sim import build_mjcf
from torchctrl.random_scenario import random_scenario


def test_three_obstacles_reach_the_mlp_file_and_the_mujoco_model(tmp_path: Path) -> None:
    scenario = random_scenario(5, obstacles=3)
    assert len(scenario.obstacles) == 3
    path = tmp_path / "mlp.pt"
    export_mlp(random_mlp_policy(scenario, SMALL_NETWORK), path, scenario, {"test": True})
    out = run_python(
        "import json, torch\n"
        "extra = {'meta.json': ''}\n"
        f"p = torch.jit.load({str(path)!r}, _extra_files=extra)\n"
        "meta = json.loads(extra['meta.json'])\n"
        "u = p(torch.tensor([[0.5, 0.5, 0.0]] * 4), torch.arange(4))\n"
        "print(json.dumps({'obstacles': meta['scenario']['obstacles'], 'shape': list(u.shape)}))\n"
    )
    record = json.loads(out.splitlines()[-1])
    expected = [[o.x, o.y, o.radius] for o in scenario.obstacles]
    assert [[o["x"], o["y"], o["radius"]] for o in record["obstacles"]] == expected
    assert record["shape"] == [4, 2]
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario))
    names = [model.geom(i).name for i in range(model.ngeom)]
    cylinders = [
        i
        for i, name in enumerate(names)
        if name.startswith("obstacle") and model.geom_type[i] == mujoco.mjtGeom.mjGEOM_CYLINDER
    ]
    assert len(cylinders) == 3
    centres = sorted(tuple(round(float(c), 6) for c in model.geom_pos[i][:2]) for i in cylinders)
    assert centres == sorted((round(o.x, 6), round(o.y, 6)) for o in scenario.obstacles)
