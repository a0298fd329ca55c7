"""operator-sim settings: flags and ``TOD_OPERATOR_SIM_*`` environment variables."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from tod_common.secoc import AuthSettings
from tod_common.settings import ServiceSettings
from tod_operator_sim.driver import DriverProfile
from tod_proto.keys import valid_vehicle_id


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
        default_factory=lambda: ["van-1=seed:1"],
        description="one per vehicle: <id>=<mission.geojson> or <id>=seed:<N> (generated)",
    )
    driver_seeds: list[str] = Field(default_factory=list, description="<id>=<N>: per-driver style seed")
    driver_profile: DriverProfile = Field(
        default="fixed", description="fixed (today's driver), calm, aggressive, hesitant, or drawn per mission")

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
        return _pairs(self.missions, "mission")

    def driver_seed(self, vehicle_id: str) -> int:
        return int(_pairs(self.driver_seeds, "driver seed").get(vehicle_id, "0"))
