"""The rebuild of every shipped artifact with handctl's own commands, in dependency order.

depth weights -> glove base -> label prior (on the data step's takes, labels raw) -> data (again:
the personalisation goes through the new label prior, so every user is remade) -> error model ->
learned merge. Each artifact is written under ``runs/``, shipped with ``handctl fit ship`` (which
refuses one fitted from a dirty tree) and committed before the next is fitted through it, so that
every manifest names a clean revision. ``handctl fit chain`` prints it as a shell script; README
("Rebuilding the shipped models") gives the same recipe.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

__all__ = ["Step", "rebuild_steps"]


@dataclasses.dataclass(frozen=True)
class Step:
    """One command of the rebuild and why it is there."""

    why: str
    command: str


# (run, options, the run it starts from, whether it reuses that run's renders). v9 renders anew:
# skinned-mesh frames of every view, hand-free frames and the camera noise models
# (docs/real_depth.md, "Training trials towards real frames").
_DEPTH_RUNS = (
    ("default", "--epochs 5 --set workers=2 --set threads=1", None, False),
    (
        "v2",
        "--epochs 5 --set workers=2 --set threads=1 --set lr=1e-3 --set data.n_takes=384",
        "default",
        True,
    ),
    (
        "v3",
        "--epochs 4 --set workers=2 --set threads=1 --set lr=5e-4 --set data.n_takes=480",
        "v2",
        True,
    ),
    (
        "v4",
        "--epochs 6 --set workers=2 --set threads=2 --set lr=3e-4 --set data.n_takes=480 "
        "--set loss_joint=0.1 --set loss_bone=0.2",
        "v3",
        True,
    ),
    (
        "v5",
        "--epochs 3 --set workers=2 --set threads=2 --set lr=2e-4 --set data.n_takes=480 "
        "--set loss_joint=0.1 --set loss_bone=0.2 --set loss_heat2d=5.0",
        "v4",
        True,
    ),
    (
        "v9",
        "--epochs 4 --set workers=2 --set threads=2 --set lr=5e-4 --set data.n_takes=480 "
        "--set data.mesh_fraction=0.5 --set data.negative_fraction=0.1 "
        "--set data.mesh_posture_prob=0.4 --set data.mesh_open_prob=0.5 "
        "--set data.mesh_left_fraction=0 --set loss_joint=0.1 --set loss_bone=0.2 "
        "--set loss_heat2d=5.0",
        "v5",
        False,
    ),
)
SHIPPED_DEPTH_RUN = _DEPTH_RUNS[-1][0]


def _commit(what: str) -> Step:
    return Step(
        f"commit the shipped {what}, so that what is fitted through it names a clean revision",
        f'git add handctl/ && git commit -m "{what} rebuilt with handctl"',
    )


def rebuild_steps(users: str, data: Path) -> list[Step]:
    """The rebuild, command by command (module docstring).

    Parameters
    ----------
    users : str
        The training users of the data step (``handctl fit data --users``): users the depth
        network is not trained on.
    data : Path
        The data step's folder.
    """
    steps: list[Step] = []
    for name, options, init, reuse in _DEPTH_RUNS:
        run = f"runs/depth/{name}"
        if reuse:
            steps.append(
                Step(
                    f"depth {name}: reuse the cached renders of {init}",
                    f"mkdir -p {run}/data && cp -l runs/depth/{init}/data/*.npz {run}/data/",
                )
            )
        init_set = "" if init is None else f" --set init_weights=runs/depth/{init}/model.pt"
        steps.append(
            Step(
                f"depth network, run {name} (README: each run starts from the one before)",
                f"handctl train depth --out {run} {options}{init_set}",
            )
        )
    steps += [
        Step(
            "ship the depth weights (with their sidecar and manifest)",
            f"handctl fit ship runs/depth/{SHIPPED_DEPTH_RUN}/model.pt --kind depth_weights",
        ),
        _commit("depth weights"),
        Step(
            "reference glove data of 250 simulated users (base-model data only)",
            "handctl train glove-data --reference-subjects 250 --seconds 60 --every 3 "
            "--fingers library --seed 0 --out runs/glove/reference-250.h5",
        ),
        Step(
            "glove base model",
            "handctl train glove-base runs/glove/reference-250.h5 --out runs/glove-base/v1 "
            "--epochs 1",
        ),
        Step(
            "ship the glove base", "handctl fit ship runs/glove-base/v1/model.pt --kind glove_base"
        ),
        _commit("glove base"),
        Step(
            "training users' takes through the new depth network and glove base",
            f"handctl fit data --users {users} --out {data}",
        ),
        Step(
            "label prior: raw depth labels of the test takes against truth",
            f"handctl fit label-prior {data} --out runs/fit/label_prior.json",
        ),
        Step(
            "ship the label prior", "handctl fit ship runs/fit/label_prior.json --kind label_prior"
        ),
        _commit("label prior"),
        Step(
            "the users again: their gloves are side-tuned through the new label prior "
            "(every user is remade; nothing else changed)",
            f"handctl fit data --users {users} --out {data}",
        ),
        Step(
            "per-angle error model (--merge error-model)",
            f"handctl fit error-model {data} --out runs/fit/error_model.json",
        ),
        Step(
            "ship the error model", "handctl fit ship runs/fit/error_model.json --kind error_model"
        ),
        _commit("error model"),
        Step(
            "learned merge, every selection (about half an hour on 47 users, two cores)",
            f"handctl fit merge {data} --out runs/fit/learned_merge.json "
            "--report runs/fit/learned_merge.selection.json",
        ),
        Step(
            "ship the learned merge",
            "handctl fit ship runs/fit/learned_merge.json --kind learned_merge",
        ),
        _commit("learned merge"),
        Step("every shipped artifact, up to date", "handctl models"),
    ]
    return steps
