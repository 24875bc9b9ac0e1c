"""Composition above the layers: one run (session), ``check`` and ``report``.

The only place that wires the runtime to the simulator; the CLI calls it. Below it,
``runtime/`` (the on-board loop) and ``sim/`` (the plant and its nodes) do not know of
each other.
"""
