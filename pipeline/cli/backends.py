"""``dfd backends``: the compute backends, their devices and versions, and why any cannot run."""

from __future__ import annotations

import json
from typing import Any

import click


def _devices(name: str) -> list[dict[str, Any]] | str:
    """The devices a backend could select, or why they cannot be listed."""
    from kernels.runtime import BackendUnavailable

    module = {"taichi": "kernels.geometric.taichi", "opencl": "kernels.geometric.opencl"}.get(name)
    if module is None:
        return [{"select": "cpu", "available": True}]
    try:
        import importlib

        return importlib.import_module(module).devices()
    except (BackendUnavailable, ImportError) as e:
        return f"unavailable: {e}"


@click.command()
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--threads", type=int, default=None, help="CPU threads of the fast backends.")
def backends(as_json: bool, threads: int | None) -> None:
    """List the backends, their devices and versions; unavailable ones with the reason."""
    from kernels.backends import AUTO_ORDER, BACKENDS, BackendSpec, get_backend
    from kernels.runtime import BackendUnavailable

    out: dict[str, Any] = {"auto_order": list(AUTO_ORDER), "backends": {}}
    for name in BACKENDS:
        entry: dict[str, Any] = {}
        try:
            entry["default"] = get_backend(BackendSpec(name, threads=threads)).describe()
            entry["available"] = True
        except (BackendUnavailable, ImportError) as e:
            entry["available"] = False
            entry["reason"] = str(e)
        entry["devices"] = _devices(name)
        out["backends"][name] = entry
    try:
        out["auto"] = get_backend(BackendSpec("auto", threads=threads)).name
    except BackendUnavailable as e:
        out["auto"] = f"unavailable: {e}"
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    for name, entry in out["backends"].items():
        if entry["available"]:
            d = entry["default"]
            vers = ", ".join(f"{k} {v}" for k, v in d.get("versions", {}).items())
            click.echo(f"{name:7s} available    default device: {d.get('device')} ({vers})")
        else:
            click.echo(f"{name:7s} unavailable  {entry['reason']}")
        devices = entry["devices"]
        if isinstance(devices, str):
            click.echo(f"        devices: {devices}")
            continue
        for dev in devices:
            state = "" if dev.get("available", True) else f"  unavailable: {dev.get('reason')}"
            label = dev.get("name") or ""
            extra = (f", {dev['type']}, {dev['compute_units']} units, {dev['memory_mib']} MiB"
                     if "compute_units" in dev else "")
            click.echo(f"        --device {dev['select']:7s} {label}{extra}{state}")
    click.echo(f"auto    → {out['auto']} (order: {', '.join(out['auto_order'])})")
