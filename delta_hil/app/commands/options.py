"""What ``sim`` and ``run`` share: the experiment's options, the configuration they give, and a result file written
whole or not at all."""
from __future__ import annotations

import argparse
import socket
import sys
from collections.abc import Callable
from typing import Any

from controller.registry import check_settings, law_names, resolve_law, with_law
from delta_hil.errors import UsageError
from delta_hil.model.params import Config, ConfigError, load_config, load_plant_overlay, nest, parse_setting, plant_config

from ..experiment import check_delay

__all__ = ["positive_seconds", "number_in", "add_experiment_options", "experiment_config", "duration_of", "plant_overlay_of",
           "add_page_options", "page_socket", "whole_number"]

#: the addresses that reach this machine only
LOOPBACK = ("127.0.0.1", "::1", "localhost")


def number_in(lo: float, hi: float, unit: str = "", above: bool = False, below: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number from ``lo`` (excluded when ``above``) to ``hi`` (excluded when ``below``);
    NaN, infinities and anything outside are refused in one line that says what is accepted."""
    def num(x: float) -> str:  # 1e6, not 1e+06
        return f"{x:g}".replace("e+0", "e").replace("e+", "e")

    accepted = (f"{'above' if above else 'from'} {num(lo)}{unit} "
                f"{'and below' if below else 'up to' if above else 'to'} {num(hi)}{unit}")

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number {accepted}, got {text!r}") from None
        if not (v > lo if above else v >= lo) or not (v < hi if below else v <= hi):  # NaN fails every comparison
            raise argparse.ArgumentTypeError(f"must be a number {accepted}, got {text}")
        return v

    return parse


#: an argparse type: a number of seconds > 0 and below 1e6 (11.6 days)
positive_seconds = number_in(0, 1e6, " s", above=True, below=True)


def add_experiment_options(ap: argparse.ArgumentParser) -> None:
    """Options shared by ``sim`` and ``run``; they override the configuration file."""
    ap.add_argument("--config", help="TOML configuration file (both nodes load the same one)")
    ap.add_argument("--json", choices=["-"], help="-: the report (report.json's content) on stdout instead of the "
                                                   "summary, everything else on stderr")
    ap.add_argument("--plant-config", metavar="FILE",
                    help="TOML overlay for the plant alone: a rig that differs from the controller's nominal model "
                         "([robot], [drive], [amplifier], timing.delay_s: its real delay)")
    ap.add_argument("--controller", metavar="LAW",
                    help=f"control law: {', '.join(law_names())} or package.module:Class (default gpi-smith)")
    ap.add_argument("--delay-ms", type=float, help="input delay in ms, a whole number of samples (default 10)")
    ap.add_argument("--preview", action=argparse.BooleanOptionalAction, default=None,
                    help="feed theta*(t+T) to the forward loop (default off, the paper's form)")
    ap.add_argument("--b0", choices=["paper", "effective"], help="input gain b0 (default paper)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="change one configuration setting after --config, e.g. predictor.input_map=scalar or "
                         "controller.omega_c=[10,10,10] (TOML values; repeatable; the flags above win)")
    ap.add_argument("--duration", type=positive_seconds, help="simulated seconds (default: the whole experiment, 15 s)")
    ap.add_argument("--out", help="run folder, new or empty (default runs/<command>-<time>)")
    ap.add_argument("--overwrite", action="store_true", help="empty the --out run folder first")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def experiment_config(args: argparse.Namespace) -> Config:
    """The configuration file with the command-line overrides applied."""
    cfg = load_config(args.config)
    if args.set:
        try:
            cfg = cfg.replace(**nest(dict(parse_setting(s) for s in args.set)))
        except ConfigError as exc:
            raise UsageError(f"--set: {exc}") from None
    if args.controller is not None:
        cfg = with_law(cfg, args.controller)
    ctl: dict = {}
    if args.preview is not None:
        ctl["preview"] = args.preview
    if args.b0 is not None:
        ctl["b0"] = args.b0
    over: dict = {"controller": ctl} if ctl else {}
    if args.delay_ms is not None:
        over["timing"] = {"delay_s": args.delay_ms * 1e-3}
    try:
        cfg = cfg.replace(**over) if over else cfg
    except ConfigError as exc:
        if args.delay_ms is not None and "timing.delay_s" in str(exc):
            raise UsageError(f"--delay-ms must be >= 0 and a whole number of {cfg.timing.sample_time_s * 1e3:g} ms samples, "
                             f"got {args.delay_ms:g}") from None
        raise
    check_settings(resolve_law(cfg.controller.law), cfg)
    Ts = cfg.timing.sample_time_s
    duration = duration_of(args, cfg)
    if duration < Ts - 1e-12:  # it would run 0 ticks and call that "completed"
        raise UsageError(f"--duration must be at least one sample ({Ts * 1e3:g} ms), got {duration:g} s")
    check_delay(cfg, duration, "the input delay")
    return cfg


def duration_of(args: argparse.Namespace, cfg: Config) -> float:
    """The run's simulated seconds: ``--duration``, else the whole experiment."""
    return args.duration if args.duration is not None else cfg.trajectory.default_duration_s


def plant_overlay_of(args: argparse.Namespace, cfg: Config) -> dict[str, dict[str, Any]] | None:
    """``--plant-config``: the overlay for the plant alone, checked against ``cfg`` (None without the option)."""
    if args.plant_config is None:
        return None
    overlay = load_plant_overlay(args.plant_config, cfg)
    check_delay(plant_config(cfg, overlay), duration_of(args, cfg), "the plant's input delay (--plant-config)")
    return overlay


def whole_number(what: str, lo: int, hi: int, low_means: str = "") -> Callable[[str], int]:
    """An argparse type: a whole number of ``what`` in [lo, hi] (``low_means``: what ``lo`` stands for)."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number of {what}, got {text!r}") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"must be {lo}{f' ({low_means})' if low_means else ''} to {hi}, got {n}")
        return n
    return parse


_port = whole_number("a TCP port", 0, 65535, "any free port")


def _host(text: str) -> str:
    """An argparse type: the page's address, an IP address or a host name; an empty one (which would bind every
    interface, and print as ":") is refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty address: give an IP address or a host name (default 127.0.0.1; "
                                         "0.0.0.0 serves every interface)")
    return text.strip()


def add_page_options(ap: argparse.ArgumentParser, option: str, help: str, default: int | None = None,
                     host_option: str = "--live-host") -> None:
    """The experiment page's port option (``option [PORT]``, 0: a free one; ``default`` without it) and its host's."""
    ap.add_argument(option, dest="live", type=_port, nargs="?", const=0, default=default, metavar="PORT", help=help)
    ap.add_argument(host_option, dest="live_host", type=_host, default="127.0.0.1", metavar="ADDRESS",
                    help="serve the page on this address instead of 127.0.0.1 (anyone who reaches it and holds the "
                         "token can stop the run)")


def page_socket(args: argparse.Namespace, option: str) -> socket.socket:
    """The page's socket, bound before anything starts (a port in use: one line, exit 2)."""
    from ..live import open_socket, require_live

    require_live(option)
    if args.live_host not in LOOPBACK:
        print(f"{option}: the page is served on {args.live_host}: anyone who can reach that address and holds the "
              "token in its URL can see the run and stop it", file=sys.stderr, flush=True)
    return open_socket("127.0.0.1" if args.live_host == "localhost" else args.live_host, args.live, option)
