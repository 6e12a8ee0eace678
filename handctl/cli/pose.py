"""``handctl pose``: the depth estimator on one depth image or a folder of them, with overlays
(issue 23), so a user checks their own camera in a minute."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("pose")(pose)


def pose(
    source: Path = typer.Argument(..., help="A depth image (PNG/TIFF) or a folder of them."),
    intrinsics: str = typer.Option(
        ...,
        "--intrinsics",
        help="fx,fy,cx,cy of the depth stream, px (e.g. 588.03,587.07,320,240).",
    ),
    depth_scale: float = typer.Option(
        1.0, "--depth-scale", help="Millimetres per raw depth unit (0.125 for 1/8 mm)."
    ),
    out: Path | None = typer.Option(
        None, "--out", help="Folder of the overlays and poses.json; default runs/pose/<timestamp>/."
    ),
    model: Path | None = typer.Option(
        None, "--model", help="Depth-to-pose weights (.pt); default: the shipped weights."
    ),
    estimator_name: str = typer.Option(
        "depth",
        "--estimator",
        help="depth (handctl's depth network), or mediapipe (MediaPipe Hands on --rgb, lifted "
        "with the depth; needs the mediapipe package, docs/real_depth.md).",
    ),
    rgb: Path | None = typer.Option(
        None, "--rgb", help="With --estimator mediapipe: colour image or folder, registered."
    ),
    hand: str = typer.Option(
        "right",
        "--hand",
        help="right or left: a left hand is estimated on the mirrored frame (depth estimator).",
    ),
    free_space: bool = typer.Option(
        True,
        "--free-space/--no-free-space",
        help="Keep the joints out of the free space in front of the observed surface (depth "
        "estimator; --no-free-space: the network's joints as they are).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the poses as JSON."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Estimate the hand in depth images: joints, alpha and an overlay PNG per frame."""
    import datetime as dt
    import json

    from handctl.cli._console import console, task_progress
    from handctl.evaluation.pose_frames import depth_images, pose_frames
    from handctl.perception.estimator import HANDS, DepthPoseEstimator

    if not depth_scale > 0:
        raise typer.BadParameter("--depth-scale must be positive")
    if estimator_name not in ("depth", "mediapipe"):
        raise typer.BadParameter("--estimator must be depth or mediapipe")
    if hand not in HANDS:
        raise typer.BadParameter(f"--hand must be one of {', '.join(HANDS)}")
    if hand != "right" and estimator_name == "mediapipe":
        raise typer.BadParameter("--hand left goes with the depth estimator")
    if (estimator_name == "mediapipe") != (rgb is not None):
        raise typer.BadParameter("--rgb goes with --estimator mediapipe (and it needs one)")
    files = depth_images(source)
    if out is None:
        out = Path("runs") / "pose" / dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    if estimator_name == "mediapipe":
        from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator

        estimator = MediaPipeRGBDEstimator.load()
    else:
        estimator = DepthPoseEstimator.load(model, hand=hand, free_space=free_space)
    with task_progress(enabled=not quiet and not as_json and len(files) > 1) as update:
        results = pose_frames(
            files,
            intrinsics,
            estimator,
            depth_scale=depth_scale,
            rgb=rgb,
            out_dir=out,
            progress=lambda d, t: update("frames", d, t),
        )
    (out / "poses.json").write_text(json.dumps(results, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(results, indent=2))
        return
    for r in results:
        console.print(_line(r))
    console.print(f"wrote [bold]{out / 'poses.json'}[/] and {len(results)} overlay(s)")


def _line(r: dict) -> str:
    if not r["found"]:
        return f"{r['file']}: no hand found"
    share = r["joints_on_surface"]
    off = r["confident_joints_off_surface"]
    return (
        f"{r['file']}: hand {'ambiguous' if r['hand_ambiguous'] else 'confident'}, "
        f"{round(23 * r['joints_confident'])}/23 joints confident, "
        f"{share:.0%} of joints on the observed surface"
        + ("" if off is None else f", {off:.0%} of confident joints off it")
        + f"; overlay {r['overlay']}"
    )
