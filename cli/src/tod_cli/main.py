"""``tod``: one entry point, one subcommand per tool; each tool parses its own flags."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

USAGE = """usage: tod <command> [options]

commands:
  demo      run the local stack (simulators, MITM, detector) and play the scenario
  attack    start, stop and list FDI attacks on the running MITM proxy
  mission   generate or show delivery missions
  dataset   generate the maneuver datasets (clean, FDI at both injection points, stealth on/off)
  train     train the LSTM turn classifiers (A-D) and export them to ONNX with model cards
  calibrate calibrate the physics residual detector on clean runs
  eval      reproduce and beat the paper's tables (Table 3, Table 5, FPR, delays, ROC AUC)
  keys      generate, rotate and show the message-authentication key file; `tod keys bench`
  certs     generate the Zenoh mesh's CA, router and per-role client certificates (TLS, mTLS, ACL)
  bench     benchmarks: physics, relay, fuzz, missions, fleet (load test), memory (10,000 vehicles),
            rest (REST latency under ingest load), console (browser)

`tod <command> --help` shows the options of a command.
"""


def _demo(argv: list[str]) -> int:
    from tod_cli.demo import demo_main

    return demo_main(argv)


def _attack(argv: list[str]) -> int:
    from tod_mitm_proxy.cli import attack_main

    return attack_main(argv)


def _mission(argv: list[str]) -> int:
    from tod_operator_sim.cli import mission_main

    return mission_main(argv)


def _dataset(argv: list[str]) -> int:
    from tod_lab.cli import dataset_main

    return dataset_main(argv)


def _train(argv: list[str]) -> int:
    from tod_lab.cli import train_main

    return train_main(argv)


def _calibrate(argv: list[str]) -> int:
    from tod_lab.calibrate import calibrate_main

    return calibrate_main(argv)


def _eval(argv: list[str]) -> int:
    from tod_lab.evaluate import eval_main

    return eval_main(argv)


def _certs(argv: list[str]) -> int:
    from tod_cli.certs import certs_main

    return certs_main(argv)


def _keys(argv: list[str]) -> int:
    from tod_cli.keys import keys_main

    return keys_main(argv)


# `tod bench <name>`: the module whose ``main(argv) -> int`` runs it (imported only when asked for)
BENCHES: dict[str, str] = {
    "physics": "tod_vehicle_sim.bench",
    "relay": "tod_mitm_proxy.bench",
    "fuzz": "tod_detector.fuzz",
    "missions": "tod_detector.bench_missions",
    "fleet": "tod_lab.bench_fleet",
    "memory": "tod_lab.bench_memory",
    "rest": "tod_lab.bench_rest",
    "console": "tod_lab.bench_console",
}


def _bench(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHES:
        print(f"usage: tod bench {{{','.join(BENCHES)}}} [options]", file=sys.stderr)
        return 2
    run: Callable[[list[str]], int] = importlib.import_module(BENCHES[argv[0]]).main
    return run(argv[1:])


COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "demo": _demo,
    "attack": _attack,
    "mission": _mission,
    "dataset": _dataset,
    "train": _train,
    "calibrate": _calibrate,
    "eval": _eval,
    "keys": _keys,
    "certs": _certs,
    "bench": _bench,
}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    command = COMMANDS.get(args[0])
    if command is None:
        print(f"tod: unknown command {args[0]!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    return command(args[1:])


if __name__ == "__main__":
    sys.exit(main())
