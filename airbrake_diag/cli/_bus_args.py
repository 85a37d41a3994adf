"""The bus options shared by ``run`` and ``replay --to-bus``: any python-can interface.

``--interface NAME`` takes any interface python-can knows (``can.VALID_INTERFACES``:
socketcan, pcan, kvaser, vector, slcan, gs_usb, socketcand, virtual, ... and plugins), its
options as ``--bus-option key=value`` (passed to ``can.Bus`` as keyword arguments; values are
read as int, float, true/false or else text). Without ``--interface``, python-can's own
configuration is used when it names an interface (``can.rc``, the ``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` environment, ``~/.canrc``,
``/etc/can.conf``: see python-can's configuration docs), else the vehicle config's ``[bus]``.
The options python-can's config carries beyond interface, channel and bitrate are passed on
too (``--bus-option`` wins over them).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from airbrake_diag.errors import ConfigError


@dataclass(frozen=True)
class BusChoice:
    """The bus to open: its config, the extra ``can.Bus`` options and where it came from."""

    config: Any   # airbrake_diag.vehicle.BusConfig
    options: dict[str, Any] = field(default_factory=dict)
    origin: str = "the vehicle config"


def add_bus_arguments(group: argparse._ActionsContainer, *, channel_help: str) -> None:
    """``--interface``, ``--channel``, ``--bus-option`` on ``group``."""
    group.add_argument("--interface", metavar="NAME",
                       help="any python-can interface (socketcan, pcan, kvaser, vector, slcan, "
                            "gs_usb, socketcand, virtual, ...; default: python-can's config "
                            "(CAN_INTERFACE, ~/.canrc) if it names one, else the vehicle "
                            "config's [bus])")
    group.add_argument("--channel", metavar="NAME", help=channel_help)
    group.add_argument("--bus-option", metavar="KEY=VALUE", action="append", default=[],
                       dest="bus_options",
                       help="a can.Bus keyword argument for the interface, e.g. bitrate=250000 "
                            "or host=10.0.0.2 (repeatable)")


def parse_bus_options(items: list[str]) -> dict[str, Any]:
    """``["bitrate=250000", "fd=false"]`` -> ``{"bitrate": 250000, "fd": False}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ConfigError(f"--bus-option {item!r}: expected KEY=VALUE (KEY a python name)")
        out[key] = _value(text.strip())
    return out


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(text, 0)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def known_interfaces() -> list[str]:
    """Every interface name python-can accepts here (plugins included), but those the
    daemon refuses (:data:`airbrake_diag.daemon.REFUSED_INTERFACES`)."""
    import can

    from airbrake_diag.daemon import REFUSED_INTERFACES

    return sorted(set(can.VALID_INTERFACES) - set(REFUSED_INTERFACES))


def check_interface(name: str) -> None:
    """ConfigError naming the known interfaces if python-can does not know ``name``."""
    from airbrake_diag.daemon import REFUSED_INTERFACES

    if name in REFUSED_INTERFACES:
        raise ConfigError(f"interface {name!r} is refused: {REFUSED_INTERFACES[name]}")
    names = known_interfaces()
    if name not in names:
        raise ConfigError(f"interface {name!r} is not a python-can interface; use one of "
                          f"{', '.join(names)}")


def python_can_config() -> dict[str, Any] | None:
    """python-can's own configuration if it names an interface, else None.

    Raises
    ------
    ConfigError
        It names an interface python-can does not know.
    """
    import can
    import can.util

    try:
        cfg = dict(can.util.load_config())
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' in str(exc):
            return None
        raise ConfigError(f"python-can's configuration: {exc}") from None
    except (ValueError, TypeError) as exc:   # a malformed CAN_CONFIG / CAN_BITRATE
        raise ConfigError(f"python-can's configuration: {exc}") from None
    return cfg if cfg.get("interface") else None


def choose_bus(args: argparse.Namespace, bus_config: Any) -> BusChoice:
    """The bus ``args`` ask for, over the vehicle's ``bus_config`` (see module docstring)."""
    options = parse_bus_options(getattr(args, "bus_options", []) or [])
    if args.interface is not None:
        check_interface(args.interface)
        cfg = dataclasses.replace(bus_config, interface=args.interface,
                                  channel=args.channel or bus_config.channel)
        return BusChoice(cfg, options, "the command line")
    pc = python_can_config()
    if pc is not None:
        check_interface(str(pc["interface"]))
        extra = {k: v for k, v in pc.items() if k not in ("interface", "channel", "bitrate")}
        cfg = dataclasses.replace(
            bus_config, interface=str(pc["interface"]),
            channel=args.channel or str(pc.get("channel") or bus_config.channel),
            bitrate=int(pc.get("bitrate") or bus_config.bitrate))
        return BusChoice(cfg, {**extra, **options}, "python-can's configuration")
    check_interface(bus_config.interface)
    if args.channel is not None:
        bus_config = dataclasses.replace(bus_config, channel=args.channel)
    return BusChoice(bus_config, options, "the vehicle config")


def check_bus_opens(choice: BusChoice) -> None:
    """Open and close the chosen bus once, before any work: a missing SocketCAN interface,
    no CAN in the kernel, a link that is down, a missing driver or a bad option is a
    :class:`ConfigError` whose one line says what to do (the daemon's reconnect with backoff
    is for an interface that was there and went away)."""
    from airbrake_diag.daemon import BusDown, explain_open_error, open_bus, socketcan_link_up

    cfg = choice.config
    try:
        bus = open_bus(cfg, choice.options)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - python-can backends raise many kinds
        raise ConfigError(explain_open_error(cfg, exc)) from exc
    try:
        if cfg.interface == "socketcan" and socketcan_link_up(cfg.channel) is False:
            raise ConfigError(explain_open_error(cfg, BusDown(f"{cfg.channel} is down")))
    finally:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - closing a test open; the daemon opens its own
            pass


def open_chosen(choice: BusChoice) -> Any:
    """The chosen bus, open (:func:`check_bus_opens`'s errors); the caller shuts it down."""
    from airbrake_diag.daemon import explain_open_error, open_bus

    try:
        return open_bus(choice.config, choice.options)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(explain_open_error(choice.config, exc)) from exc


__all__ = ["BusChoice", "add_bus_arguments", "check_bus_opens", "check_interface",
           "choose_bus", "known_interfaces", "open_chosen", "parse_bus_options",
           "python_can_config"]
