"""operator-sim settings: flags and ``TOD_OPERATOR_SIM_*`` environment variables."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from tod_common.secoc import AuthSettings
from tod_common.settings import ServiceSettings
from tod_operator_sim.driver import DriverProfile
from tod_proto.keys import valid_vehicle_id

#: ``--fleet N`` adds vehicles fleet-0001 .. fleet-N (vehicle-sim's ``--fleet`` names the same vans).
FLEET_ID_FORMAT = "fleet-{:04d}"
#: Mission seed of fleet vehicle i (missions generated on the synthetic grid, like ``seed:<N>``).
FLEET_MISSION_SEED0 = 1000


def fleet_vehicle_id(i: int) -> str:
    return FLEET_ID_FORMAT.format(i)


def _pairs(value: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in value:
        vid, sep, rhs = item.partition("=")
        if not sep or not rhs or not valid_vehicle_id(vid):
            raise ValueError(f"bad {what} {item!r}: expected <vehicle-id>=<value>")
        if vid in out:
            raise ValueError(f"duplicate vehicle id {vid!r} in {what}")
        out[vid] = rhs
    return out


class OperatorSimSettings(ServiceSettings, AuthSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_OPERATOR_SIM_")

    missions: list[str] = Field(
        default=["van-1=seed:1"],
        description="a vehicle's mission: <id>=<mission.geojson> or <id>=seed:<N> (generated); repeatable, one "
                    "per vehicle",
    )
    driver_seeds: list[str] = Field(default=[], description="<id>=<N>: a driver's style seed (repeatable)")
    driver_profile: DriverProfile = Field(
        default="fixed", description="fixed (today's driver), calm, aggressive, hesitant, or drawn per mission")
    fleet_size: int = Field(default=0, ge=0, le=20_000,
                       description="also drive fleet-0001..fleet-N on generated missions (seed 1000 + i)")

    @field_validator("missions")
    @classmethod
    def _check_missions(cls, value: list[str]) -> list[str]:
        _pairs(value, "mission")
        return value

    @field_validator("driver_seeds")
    @classmethod
    def _check_seeds(cls, value: list[str]) -> list[str]:
        for vid, n in _pairs(value, "driver seed").items():
            if not n.isdigit():
                raise ValueError(f"driver seed of {vid} must be a non-negative integer")
        return value

    def mission_sources(self) -> dict[str, str]:
        out = _pairs(self.missions, "mission")
        for i in range(1, self.fleet_size + 1):
            out.setdefault(fleet_vehicle_id(i), f"seed:{FLEET_MISSION_SEED0 + i}")
        return out

    def driver_seed(self, vehicle_id: str) -> int:
        seeds = _pairs(self.driver_seeds, "driver seed")
        if vehicle_id in seeds:
            return int(seeds[vehicle_id])
        prefix = FLEET_ID_FORMAT.split("{")[0]
        if vehicle_id.startswith(prefix) and vehicle_id[len(prefix):].isdigit():
            return int(vehicle_id[len(prefix):])  # each fleet driver its own style
        return 0
