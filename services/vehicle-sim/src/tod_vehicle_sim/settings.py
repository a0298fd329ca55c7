"""vehicle-sim settings: flags and ``TOD_VEHICLE_SIM_*`` environment variables."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from tod_common.settings import ServiceSettings
from tod_proto.keys import valid_vehicle_id

CONFIGS = ("ev1", "ev2", "ev4")


class VehicleSimSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_VEHICLE_SIM_")

    vehicles: list[str] = Field(
        default_factory=lambda: ["van-1:ev4"],
        description="vehicles to simulate, as <id>:<ev1|ev2|ev4>",
    )
    seed: int = 0
    command_timeout_s: float = Field(
        default=0.5, gt=0.0, description="sim seconds without a command before failsafe braking"
    )
    telemetry_direct: bool = Field(
        default=False,
        description="publish on tod/<v>/telemetry directly instead of telemetry/raw (no relay in the path)",
    )
    mission_wait_s: float = Field(default=60.0, gt=0.0, description="wall seconds to wait for each vehicle's mission")
    max_vehicles: int = Field(default=10_000, ge=1)

    @field_validator("vehicles")
    @classmethod
    def _check_vehicles(cls, value: list[str]) -> list[str]:
        seen: set[str] = set()
        for item in value:
            vid, sep, config = item.partition(":")
            if not sep or config not in CONFIGS or not valid_vehicle_id(vid):
                raise ValueError(f"bad vehicle {item!r}: expected <id>:<ev1|ev2|ev4> with id [A-Za-z0-9_-]{{1,64}}")
            if vid in seen:
                raise ValueError(f"duplicate vehicle id {vid!r}")
            seen.add(vid)
        return value

    def fleet(self) -> list[tuple[str, str]]:
        return [tuple(v.split(":", 1)) for v in self.vehicles]  # type: ignore[misc]
