"""``python -m tod_common.secoc_bench [-n N]``: the median cost of signing and verifying one message.

A telemetry sample (HMAC) and a context event (Ed25519), through :class:`tod_common.secoc.Signer`,
:class:`~tod_common.secoc.Verifier` and the codec: the module that runs (compiled or not, :mod:`tod_common.native`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

from tod_common.keyring import Keyring
from tod_common.secoc import Signer, Verifier


def _median_us(fn: Callable[[], object], n: int) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    return times[n // 2] / 1000.0


def bench(n: int = 2000) -> dict[str, float]:
    """Median sign / verify cost (us per message) of a telemetry sample (HMAC) and a context event (Ed25519)."""
    from tod_common.keyring import generate, parse_keyring
    from tod_proto import codec, tod_pb2  # the bench needs real messages

    ring = parse_keyring(generate())
    out: dict[str, float] = {}
    tel = tod_pb2.Telemetry(header=codec.header("van-1", 0, 0.1), config=tod_pb2.DRIVETRAIN_CONFIG_EV4,
                            battery_soc=0.8, velocity_mps=8.3, yaw_rate_radps=0.12, latitude_deg=48.1,
                            longitude_deg=11.5, wheel_speed_radps=[26.0, 26.1, 26.0, 26.2],
                            echo=tod_pb2.CommandEcho(seq=1, steering_wheel_deg=12.0, accelerator_pct=20.0))
    for _ in range(4):
        tel.motors.add(position=tod_pb2.MOTOR_POSITION_FRONT_LEFT, speed_rpm=3000.0, torque_nm=50.0, power_w=1e4)
    ev = tod_pb2.ContextEvent(header=codec.header("van-1", 0, 1.0), event_id="ev-1",
                              kind=tod_pb2.CONTEXT_KIND_WEATHER, latitude_deg=48.1, longitude_deg=11.5,
                              radius_m=150.0, t_start=1.0, description="rain")
    for name, msg, role, stream in (("telemetry_hmac", tel, "vehicle", "telemetry"),
                                    ("context_ed25519", ev, "operator", "context")):
        out.update(_bench_one(name, ring, msg, role, stream, n))
    return out


def _bench_one(name: str, ring: Keyring, msg: Any, role: str, stream: str, n: int) -> dict[str, float]:
    from tod_proto import codec

    signer = Signer(ring, role)
    seq = iter(range(10**9))

    def sign() -> bytes:
        msg.header.seq = next(seq)
        return signer.payload(msg, stream)

    out = {f"{name}_sign_us": _median_us(sign, n)}
    payloads = [sign() for _ in range(n)]
    ver = Verifier(ring, require=True)
    it = iter(payloads)
    cls = type(msg)
    out[f"{name}_decode_verify_us"] = _median_us(
        lambda: ver.verify(codec.decode(cls, next(it), key_vehicle="van-1"), stream), n)
    out[f"{name}_decode_us"] = _median_us(lambda: codec.decode(cls, payloads[0], key_vehicle="van-1"), n)
    out[f"{name}_verify_us"] = out[f"{name}_decode_verify_us"] - out[f"{name}_decode_us"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_common.secoc_bench", description=(__doc__ or "").split("\n")[0])
    p.add_argument("-n", type=int, default=2000, help="messages per figure")
    ns = p.parse_args(argv)
    for k, v in bench(max(10, ns.n)).items():
        print(f"{k:32s} {v:9.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
