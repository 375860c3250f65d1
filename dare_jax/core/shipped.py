"""The weight files that ship with dare-jax, found from any working directory.

They live in the repository's ``data/`` folder, which the package reaches as
``dare_jax/shipped`` (a link in the source tree; a wheel holds the files themselves, as
package data): an editable install and an installed wheel find them the same way.

    dare          data/dare_cpu.npz        the DARE policy (``export``), card data/dare_cpu.md
    dare-onboard  data/dare_cpu_1step.npz  its one-step student (``distill``), the onboard
                                           default, card data/dare_cpu_1step.md
    ariadne       data/ariadne_cpu.npz     the ARiADNE baseline (``export-rl``), card data/ariadne_cpu.md
"""

from __future__ import annotations

from pathlib import Path

from dare_jax.core.errors import DareError

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "shipped"
SHIPPED = {"dare": "dare_cpu.npz", "dare-onboard": "dare_cpu_1step.npz", "ariadne": "ariadne_cpu.npz"}


def shipped_weights(planner: str) -> Path:
    """The shipped weight file of a learned planner (``dare``, ``dare-onboard`` or ``ariadne``)."""
    if planner not in SHIPPED:
        raise DareError(f"no shipped weights for planner {planner!r}; shipped: {', '.join(SHIPPED)}")
    path = SHIPPED_DIR / SHIPPED[planner]
    if not path.is_file():
        raise DareError(f"the shipped weights of {planner!r} are missing from this install ({path}); "
                        f"pass --weights {planner}=FILE")
    return path


def shipped_card(planner: str) -> Path:
    """The model card beside a shipped weight file."""
    return shipped_weights(planner).with_suffix(".md")
