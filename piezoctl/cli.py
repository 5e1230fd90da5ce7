"""The ``piezoctl`` command line.

Every subcommand's arguments are defined here; handlers live in other modules and
are looked up lazily from :data:`HANDLERS` (``"module:function"``).  A handler takes
the argparse Namespace and returns an int exit code:

    0  ok            1  a check failed            2  bad input (config, arguments)

A :class:`~piezoctl.config.ConfigError` raised anywhere in a handler (this includes
a missing/unreadable config file and TOML syntax errors) is printed as one line,
``piezoctl: error: <key>: <rule>``, and gives exit code 2.  Handlers must load and
validate the config before they create any output directory.

Argument errors take the same one-line form (``piezoctl: error: --duration: must be
finite, got inf``), not argparse's usage block: numeric flags that stand in for a
config key are checked against that key's rule. An ``--out`` that cannot be
written is rejected before the handler runs. Ctrl-C exits 130 with one line.
"""
from __future__ import annotations

import argparse
import importlib
import math
import re
import sys

from piezoctl import __version__

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130

#: command -> "module:function"; the module is imported only when the command runs.
HANDLERS: dict[str, str] = {
    "config show": "piezoctl.cli:cmd_config_show",
    "run": "piezoctl.pipeline:cmd_run",
    "generate": "piezoctl.codegen.cli:cmd_generate",
    "simulate": "piezoctl.sim.cli:cmd_simulate",
    "check-gains": "piezoctl.verify.cli:cmd_check_gains",
    "tune": "piezoctl.verify.cli:cmd_tune",
    "stability": "piezoctl.verify.cli:cmd_stability",
    "build": "piezoctl.codegen.target.cli:cmd_build",
    "pil": "piezoctl.codegen.target.cli:cmd_pil",
    "report": "piezoctl.codegen.target.cli:cmd_report",
    "campaign": "piezoctl.campaign.cli:cmd_campaign",
    "identify fit": "piezoctl.identify.cli:cmd_fit",
    "identify predict": "piezoctl.identify.cli:cmd_predict",
    "simulate --campaign-case": "piezoctl.campaign.cli:cmd_campaign_case",
}

_SUMMARY = {
    "config show": "print the validated config (embedded default or --config FILE) as TOML",
    "run": "run the whole pipeline (9 stages), write DIR/report.json",
    "generate": "generate C and Python model code from the symbolic model",
    "simulate": "simulate the closed loop (continuous or sampled controller)",
    "check-gains": "check the gain conditions of Theorem 1",
    "tune": "propose gains for a sample rate, write a config FILE",
    "stability": "local stability analysis of the closed loop",
    "build": "compile the generated C for host or cortex-m4f",
    "pil": "processor-in-the-loop test on the target (QEMU)",
    "report": "target report (code size, stack, timing)",
    "identify fit": "identify the hysteresis of a measured record, write a config FILE",
    "identify predict": "the config's displacement for a record's voltage column, as CSV",
    "campaign": "robustness campaign: N firmware-loop cases over the [campaign] box (local or Dask)",
}


class NotBuilt(Exception):
    """The handler's module or function does not exist yet."""


def _epilog() -> str:
    width = max(len(c) for c in _SUMMARY)
    lines = ["commands:"]
    lines += [f"  {c:<{width}}  {s}" for c, s in _SUMMARY.items()]
    lines += ["", "exit codes: 0 ok, 1 check failed, 2 bad input (config or arguments)"]
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``piezoctl: error: --flag: <rule>``, exit 2."""

    def error(self, message):
        message = re.sub(r"^argument ([^:]+): ", r"\1: ", " ".join(str(message).split()))
        self.exit(EXIT_BAD_INPUT, f"piezoctl: error: {message}\n")


def _key_flag(flag: str, key: str):
    """argparse type: a flag value checked by the rule of config *key*."""
    def parse(text):
        from piezoctl.config import ConfigError, check_flag
        try:
            return check_flag(flag, key, float(text))
        except ValueError as e:
            if isinstance(e, ConfigError):
                raise argparse.ArgumentTypeError(e.rule) from None
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    return parse


def _rate_flag(text):
    """argparse type of --sample-rate: 1/HZ must be a valid target.sample_period."""
    from piezoctl.rules import RULES
    r = RULES["target.sample_period"]
    lo, hi = 1.0 / r.hi, 1.0 / r.lo
    try:
        hz = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(hz) and lo <= hz <= hi):
        raise argparse.ArgumentTypeError(
            f"must be in [{lo:g}, {hi:g}] Hz (1/target.sample_period), got {hz!r}")
    return hz


def _count(lo: int, hi: int):
    """argparse type: an integer in [lo, hi]."""
    def parse(text):
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {n}")
        return n
    return parse


class _CampaignCase(argparse.Action):
    """simulate --campaign-case DIR ID: a re-run of one campaign case, its own handler."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.handler_key = "simulate --campaign-case"


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="complete config TOML file (default: the embedded default)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="piezoctl",
        description="Observer-based adaptive control of piezo actuators: "
                    "CasADi model -> generated C + Python model -> verification.",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"piezoctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def add(name: str, **kw) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=_SUMMARY.get(name, ""), description=_SUMMARY.get(name), **kw)
        p.set_defaults(handler_key=name)
        return p

    # config show
    p = sub.add_parser("config", help="config commands: config show")
    csub = p.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    csub.required = True
    ps = csub.add_parser("show", help=_SUMMARY["config show"], description=_SUMMARY["config show"])
    _add_config(ps)
    ps.set_defaults(handler_key="config show")

    # identify fit | predict
    p = sub.add_parser("identify", help="identification commands: identify fit, identify predict")
    isub = p.add_subparsers(dest="identify_command", metavar="SUBCOMMAND")
    isub.required = True
    pf = isub.add_parser("fit", help=_SUMMARY["identify fit"], description=_SUMMARY["identify fit"])
    pf.add_argument("data", metavar="DATA.csv", help="record with time_s,displacement_um,voltage_V")
    pf.add_argument("--out", metavar="FILE", required=True, help="config TOML file to write")
    pf.add_argument("--model", choices=("piezo", "piecewise_linear", "bouc_wen", "prandtl_ishlinskii"),
                    default="piezo", help="hysteresis model (default: piezo, the Duhem (10)-(11))")
    pf.add_argument("--resonance-hz", metavar="F", type=float, default=None,
                    help="assumed first resonance in Hz (default: estimated from a voltage step's ring)")
    pf.add_argument("--damping", metavar="Z", type=float, default=None,
                    help="assumed damping ratio (default: estimated with the resonance)")
    pf.add_argument("--report", metavar="DIR", default=None,
                    help="also write report.md, report.json and the plots into DIR")
    pf.set_defaults(handler_key="identify fit")
    pp = isub.add_parser("predict", help=_SUMMARY["identify predict"], description=_SUMMARY["identify predict"])
    _add_config(pp)
    pp.add_argument("data", metavar="DATA.csv", help="record with time_s and voltage_V (other columns ignored)")
    pp.add_argument("--out", metavar="PRED.csv", required=True, help="CSV file to write: time_s,displacement_um")
    pp.set_defaults(handler_key="identify predict")

    p = add("run")
    _add_config(p)
    p.add_argument("--out", metavar="DIR", default="./piezoctl-out",
                   help="output directory (default: ./piezoctl-out)")
    p.add_argument("--campaign", metavar="N", type=int, default=None,
                   help="also run a robustness campaign of N cases (seed 0) into DIR/campaign and the report")

    p = add("generate")
    _add_config(p)
    p.add_argument("--out", metavar="DIR", default="./generated",
                   help="output directory (default: ./generated)")
    p.add_argument("--precision", choices=("float", "double", "both"), default="both",
                   help="C real type(s) to generate (default: both)")
    p.add_argument("--check", action="store_true",
                   help="do not write; exit 1 if DIR differs from what would be generated")

    p = add("simulate")
    _add_config(p)
    p.add_argument("--out", metavar="DIR", default="./piezoctl-out",
                   help="output directory (default: ./piezoctl-out)")
    p.add_argument("--loop", choices=("continuous", "sampled"), default="continuous",
                   help="continuous-time controller or sampled controller (default: continuous)")
    p.add_argument("--duration", metavar="S", type=_key_flag("--duration", "simulation.duration"),
                   default=None,
                   help="simulated time in s (default: simulation.duration)")
    p.add_argument("--campaign-case", nargs=2, metavar=("DIR", "ID"), default=None, action=_CampaignCase,
                   help="re-run case ID of the campaign in DIR alone, with its trace (into --out)")

    p = add("campaign")
    _add_config(p)
    p.add_argument("--samples", metavar="N", type=int, required=True, help="number of cases (>= 1)")
    p.add_argument("--seed", metavar="S", type=int, default=0, help="draw seed (>= 0, default 0)")
    p.add_argument("--out", metavar="DIR", default="./campaign-out",
                   help="out directory; re-running into it resumes (default: ./campaign-out)")
    p.add_argument("--workers", metavar="K", type=int, default=None,
                   help="local worker processes (default: every core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the cases on this dask.distributed scheduler (extra 'cluster')")

    p = add("check-gains")
    _add_config(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = add("tune")
    _add_config(p)
    p.add_argument("--sample-rate", metavar="HZ", default=None,
                   type=_rate_flag,
                   help="controller sample rate in Hz (default: 1/target.sample_period)")
    p.add_argument("--out", metavar="FILE", required=True, help="config TOML file to write")

    p = add("stability")
    _add_config(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = add("build")
    p.add_argument("--target", choices=("host", "cortex-m4f"), required=True)
    p.add_argument("--precision", choices=("float", "double"), default="float",
                   help="C real type (default: float)")
    p.add_argument("--out", metavar="DIR", default="./build",
                   help="build directory (default: ./build)")

    p = add("pil")
    _add_config(p)
    p.add_argument("--vectors", metavar="N", type=_count(1, 10 ** 6), default=100,
                   help="number of test vectors (default: 100)")

    p = add("report")
    _add_config(p)
    p.add_argument("--target", choices=("cortex-m4f",), required=True)
    p.add_argument("--out", metavar="DIR", default="./piezoctl-out",
                   help="output directory (default: ./piezoctl-out)")
    return parser


def resolve_handler(command: str):
    """Import and return the handler of *command*; raise NotBuilt if it does not exist.

    Only a ModuleNotFoundError for the handler's own module (or one of its parent
    packages) means "not built"; an import error inside an existing module propagates.
    """
    modname, funcname = HANDLERS[command].split(":")
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        parts = modname.split(".")
        own = {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        if e.name in own:
            raise NotBuilt(command) from None
        raise
    func = getattr(mod, funcname, None)
    if func is None:
        raise NotBuilt(command)
    return func


def error(msg: str) -> None:
    """Print a one-line error to stderr."""
    print("piezoctl: error: " + " ".join(str(msg).split()), file=sys.stderr)


def cmd_config_show(args) -> int:
    from piezoctl.config import dump_toml, load_config
    cfg = load_config(args.config)
    sys.stdout.write(dump_toml(cfg))
    return EXIT_OK


#: commands whose --out is a file (the rest write a directory)
_OUT_FILE = {"tune", "identify fit", "identify predict"}


def _check_out(args) -> None:
    """Reject an --out that cannot be written, before the handler does any work."""
    out = getattr(args, "out", None)
    if out is None or getattr(args, "check", False):
        return
    from piezoctl.outdir import check_out
    check_out(out, "--out", is_file=args.handler_key in _OUT_FILE)


def threading_main() -> bool:
    """True in the main thread, the only one that may set a signal handler."""
    import threading
    return threading.current_thread() is threading.main_thread()


def main(argv: list[str] | None = None) -> int:
    import signal

    from piezoctl import outdir
    from piezoctl.config import ConfigError

    prev = signal.signal(signal.SIGINT, outdir.on_sigint) if threading_main() else None
    outdir.INTERRUPTS.clear()  # this command's interrupts only
    try:
        parser = build_parser()
        args = parser.parse_args(argv)  # bad arguments: one line, exit 2
        command = args.handler_key
        try:
            handler = resolve_handler(command)
        except NotBuilt:
            print(f"piezoctl {command}: not built yet", file=sys.stderr)
            return EXIT_FAIL
        try:
            _check_out(args)
            rc = handler(args)
        except ConfigError as e:
            error(str(e))
            return EXIT_BAD_INPUT
        rc = EXIT_OK if rc is None else int(rc)
        if outdir.INTERRUPTS and rc != EXIT_INTERRUPTED:  # swallowed on the way: still an interrupt
            raise KeyboardInterrupt
        return rc  # (a command that reported its own interrupt returns 130 itself)
    except KeyboardInterrupt:
        # a second interrupt still pending (a library's own handler may re-raise the signal)
        # must not turn exit 130 into death by SIGINT during shutdown
        if prev is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            prev = None
        outdir.INTERRUPTS.clear()
        # outputs are staged and swapped in at the end: an interrupted run leaves none
        print("piezoctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if prev is not None:
            signal.signal(signal.SIGINT, prev)


if __name__ == "__main__":
    raise SystemExit(main())
