"""``python -m dare_jax``: the ``dare-jax`` command line."""

from dare_jax.cli import entry

entry()
