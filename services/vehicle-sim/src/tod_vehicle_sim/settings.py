"""vehicle-sim settings: flags and ``TOD_VEHICLE_SIM_*`` environment variables."""

from __future__ import annotations

from typing import cast

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from tod_common.secoc import AuthSettings
from tod_common.settings import ServiceSettings
from tod_proto.keys import valid_vehicle_id
from tod_vehicle_sim.params import CONFIGS, Config
from tod_vehicle_sim.plant import PLANTS, PlantProfile

#: ``--fleet N`` adds vans fleet-0001 .. fleet-N (operator-sim's ``--fleet`` drives the same ids).
FLEET_ID_FORMAT = "fleet-{:04d}"


def fleet_vehicle_id(i: int) -> str:
    return FLEET_ID_FORMAT.format(i)


class VehicleSimSettings(ServiceSettings, AuthSettings):
    model_config = SettingsConfigDict(env_prefix="TOD_VEHICLE_SIM_")

    vehicles: list[str] = Field(
        default=["van-1:ev4"],
        description="vehicle to simulate, as <id>:<ev1|ev2|ev4>[:<plant>] (the plant overrides --plant; "
                    "repeatable: --vehicle van-1:ev4 --vehicle van-2:ev2:spread)",
    )
    plant: PlantProfile = Field(
        default="nominal",
        description="plant profile of every vehicle without its own: nominal (the physics core as is), "
                    "spread (each van drawn from the fleet distribution) or adverse (spread plus low friction, "
                    "gusts, grades, 3x sensor noise)",
    )
    seed: int = Field(default=0, description="sensor noise, the world (road, weather) and which vans are drawn")
    command_timeout_s: float = Field(
        default=0.5, gt=0.0, description="sim seconds without a command before failsafe braking"
    )
    telemetry_direct: bool = Field(
        default=False,
        description="publish on tod/<v>/telemetry directly instead of telemetry/raw (no relay in the path)",
    )
    mission_wait_s: float = Field(default=60.0, gt=0.0, description="wall seconds to wait for each vehicle's mission")
    max_vehicles: int = Field(default=10_000, ge=1,
                              description="vehicles whose message-authentication state is kept (4 streams each)")
    fleet_size: int = Field(default=0, ge=0, le=20_000,
                       description="also simulate fleet-0001..fleet-N (ev1, ev2, ev4 in turn; the --plant profile)")

    @field_validator("vehicles")
    @classmethod
    def _check_vehicles(cls, value: list[str]) -> list[str]:
        seen: set[str] = set()
        for item in value:
            parts = item.split(":")
            ok = 2 <= len(parts) <= 3 and parts[1] in CONFIGS and valid_vehicle_id(parts[0])
            if ok and len(parts) == 3 and parts[2] not in PLANTS:
                raise ValueError(f"bad vehicle {item!r}: unknown plant {parts[2]!r}, expected one of "
                                 f"{', '.join(PLANTS)}")
            if not ok:
                raise ValueError(f"bad vehicle {item!r}: expected <id>:<ev1|ev2|ev4>[:<plant>] with id "
                                 f"[A-Za-z0-9_-]{{1,64}}")
            if parts[0] in seen:
                raise ValueError(f"duplicate vehicle id {parts[0]!r}")
            seen.add(parts[0])
        return value

    def fleet(self) -> list[tuple[str, Config, PlantProfile]]:
        """(vehicle id, drivetrain config, plant profile) of every vehicle."""
        out = []
        for item in self.vehicles:
            parts = item.split(":")
            plant = parts[2] if len(parts) == 3 else self.plant
            out.append((parts[0], cast(Config, parts[1]), cast(PlantProfile, plant)))
        named = {vid for vid, _c, _p in out}
        for i in range(1, self.fleet_size + 1):
            vid = fleet_vehicle_id(i)
            if vid not in named:
                out.append((vid, CONFIGS[(i - 1) % len(CONFIGS)], self.plant))
        return out
