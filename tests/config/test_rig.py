"""The rig file: configs/rig/sim.toml is the built-in simulated rig, and loads strictly."""

from __future__ import annotations

from pathlib import Path

import pytest

from handctl.config.rig import SIM_RIG_HEADER, load_rig, rig_to_toml, sim_rig
from handctl.errors import ConfigError
from handctl.sim.devices import SimGloveConfig, SimImuConfig

SIM_TOML = Path(__file__).resolve().parents[2] / "configs" / "rig" / "sim.toml"


def test_sim_toml_is_the_built_in_rig() -> None:
    expected = rig_to_toml(sim_rig(), header=SIM_RIG_HEADER)
    assert SIM_TOML.read_text() == expected, (
        "configs/rig/sim.toml is stale: regenerate it from handctl.config.rig.sim_rig()"
    )
    assert load_rig(SIM_TOML) == load_rig(None)


def test_device_tables_get_their_kind_specific_class() -> None:
    rig = load_rig(SIM_TOML)
    assert isinstance(rig.devices["imu_head"], SimImuConfig)
    assert isinstance(rig.devices["glove"], SimGloveConfig)
    assert rig.devices["glove"].rate_hz == 60.0
    assert {d.topic for d in rig.devices.values() if isinstance(d, SimImuConfig)} == {
        "/imu/head",
        "/imu/upper_arm",
        "/imu/forearm",
        "/imu/board",
    }


def test_overrides_reach_device_tables() -> None:
    rig = load_rig(
        None, ["devices.glove.rate_hz=90", "sim.subject=bob", "devices.imu_board.enabled=false"]
    )
    assert rig.devices["glove"].rate_hz == 90.0
    assert rig.sim.subject == "bob"
    assert "imu_board" not in rig.enabled_devices()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "devices.glove.rat_hz=3",
            r"devices\.glove\.rat_hz: unknown key \(did you mean devices\.glove\.rate_hz\?\)",
        ),
        ("devices.imu_head.segment=leg", r"devices\.imu_head\.segment: 'leg' is not one of"),
        ("devices.glove.rate_hz=0", r"rate_hz must be in \(0, 10000\]"),
        ("sim.seed=one", r"sim\.seed: expected int"),
    ],
)
def test_bad_values_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_rig(SIM_TOML, [override])


def test_two_devices_on_one_topic_are_refused(tmp_path: Path) -> None:
    from handctl.recording.recorder import Recorder

    rig = load_rig(None, ['devices.imu_forearm.topic="/imu/head"', "recorder.duration_s=1"])
    with pytest.raises(
        ConfigError, match=r"devices\.imu_head and devices\.imu_forearm both write /imu/head"
    ):
        Recorder(rig, tmp_path / "t.mcap").run()
    assert not (tmp_path / "t.mcap").exists()
