"""``btfcompress bases``: each basis and model, what --order and --coeffs mean, its options.

The option lists are read from the constructors' signatures (and, for
``neural``, from the installed trainer's configuration), so they stay true;
``encode`` checks ``--option`` names against the same lists before any work.
"""

from __future__ import annotations

import inspect
from typing import Any

from ..errors import BtfError
from . import common_options

#: name -> (what it is, what --order means, what --coeffs means)
MEANING: dict[str, tuple[str, str, str]] = {
    "legendre-fourier": (
        "cast-shadow Legendre-Fourier basis, eq. (14) of Ramamoorthi et al. 2005",
        "K: all (K+1)^2 functions up to order K (+1 with constant=true; even=true adds the "
        "even-Legendre terms)",
        "K: the first K functions of the smallest order that has K, per channel",
    ),
    "ptm": (
        "polynomial texture map: polynomial in the light's (lx, ly)",
        "K: every monomial lx^i ly^j with i + j <= K (K = 2: the classic 6-term biquadratic)",
        "K: the first K monomials of the smallest order that has K, per channel",
    ),
    "sh": (
        "real spherical harmonics evaluated on the hemisphere",
        "L: all (L+1)^2 harmonics of degree <= L",
        "K: the first K harmonics, per channel",
    ),
    "hsh": (
        "hemispherical harmonics (Gautron et al. 2004)",
        "L: all (L+1)^2 functions of degree <= L",
        "K: the first K functions, per channel",
    ),
    "ptm-lrgb": (
        "LRGB PTM: one biquadratic luminance PTM plus per-texel chroma (fitted, not learned)",
        "only 2 (the biquadratic PTM); the same as --coeffs 6 + channels",
        "6 + channels (9 for RGB): 6 luminance coefficients and one chroma value per channel",
    ),
    "pca": (
        "PCA learned from the data (joint RGB by default), extended to new lights analytically",
        "not used (learned from the data: give --coeffs)",
        "K: principal components per texel (joint=true) or per channel (joint=false)",
    ),
    "neural": (
        "per-texel 8-bit latents and a small MLP decoder, trained on the CPU inside encode",
        "not used (learned from the data: give --coeffs)",
        "K: latents per texel",
    ),
}

#: Parameters that are not user options (the CLI sets them from other flags).
_NOT_OPTIONS = {"self", "order", "channels", "num_coeffs", "chroma_coeffs", "ridge"}


def _params(fn) -> dict[str, Any]:
    out = {}
    for p in inspect.signature(fn).parameters.values():
        if p.name in _NOT_OPTIONS or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        out[p.name] = None if p.default is p.empty else p.default
    return out


def known_options(name: str) -> dict[str, Any]:
    """Option name -> default for basis or model ``name`` (a :class:`BtfError` if unknown)."""
    from ..bases import available_bases, basis_class
    from ..models import available_models, get_model, load_trainer

    if name in available_models():
        cls = get_model(name)
        out = {**_params(cls.__init__), **_params(cls.build)}
        if name == "neural":
            import dataclasses

            out["config"] = "default"
            try:
                cfg = load_trainer("neural").resolve_config()
                out.update({f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})
            except BtfError:
                pass
        return out
    if name in available_bases():
        return _params(basis_class(name).__init__)
    raise BtfError(f"--basis: unknown basis {name!r}; expected one of: {', '.join(names())}")


#: Written by `encode --scene` (a basis's kept functions, and the model that projects onto
#: them), never chosen by name.
INTERNAL = frozenset({"subset", "scene-subset"})


def names() -> list[str]:
    """Every basis and light model name, in the order of :data:`MEANING` then the rest."""
    from ..models import model_names

    everything = set(model_names()) - INTERNAL
    return [n for n in MEANING if n in everything] + sorted(everything - set(MEANING))


def check_options(name: str, options: dict[str, Any]) -> None:
    """Refuse ``--option`` names that ``name`` does not take, listing the ones it does."""
    if name not in names():
        raise BtfError(f"--basis: unknown basis {name!r}; expected one of: {', '.join(names())}")
    known = known_options(name)
    unknown = sorted(set(options) - set(known))
    if unknown:
        listed = ", ".join(sorted(known)) if known else "none"
        raise BtfError(
            f"--option {unknown[0]}: {name} has no option {unknown[0]!r}; its options: {listed} "
            "(see btfcompress bases)"
        )


def catalog() -> list[dict[str, Any]]:
    out = []
    for name in names():
        what, order, coeffs = MEANING.get(name, ("", "", ""))
        out.append(
            {
                "name": name,
                "what": what,
                "order": order,
                "coeffs": coeffs,
                "options": known_options(name),
            }
        )
    return out


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bases",
        help="list every basis and model, what --order/--coeffs mean, and their options",
        description="List every basis and light model that encode --basis takes: what it is, "
        "what --order and --coeffs mean for it, and its --option KEY=VALUE names with defaults.",
    )
    common_options(p)
    p.set_defaults(func=run)


def run(args) -> dict | None:
    entries = catalog()
    if args.json:
        return {"bases": entries}
    for e in entries:
        print(f"{e['name']}: {e['what']}")
        print(f"  --order  {e['order']}")
        print(f"  --coeffs {e['coeffs']}")
        opts = ", ".join(f"{k}={v!r}" for k, v in e["options"].items()) or "none"
        print(f"  --option {opts}")
    return None
