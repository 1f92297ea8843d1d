"""Hide this CPU's bf16 from the frozen trainer, and nothing else.

The hard study's units must train at fp32 (every recorded unit did), and the frozen trainer
(de9c492) turns the config's ``train.precision = "bf16"`` into fp32 only where
``torch.ops.mkldnn._is_mkldnn_bf16_supported()`` is False. oneDNN counts every AVX-512 CPU as
bf16-capable, so the one environment knob that makes it say False, ``ONEDNN_MAX_CPU_ISA=AVX2``,
also takes oneDNN's AVX-512 fp32 kernels away. With ``MONOLIFT_NO_BF16=1`` and this directory
first on ``PYTHONPATH``, Python imports this file at start-up (``site``'s ``sitecustomize``
hook) and, once ``torch`` is imported, makes that one query answer False, in every process the
unit starts. No arithmetic changes: the trainer trains fp32 (no autocast) on oneDNN's AVX-512
fp32 kernels, whose fp32 results differ from the AVX2 kernels' only in rounding, as two hosts'
do. ``scripts/study_units.py`` records the variable in each unit's ``machine.isa_limits``.

Processes that never import torch (the simulator's) are untouched: the hook waits for the
import and does not trigger it.
"""

import os
import sys

ENV = "MONOLIFT_NO_BF16"


def hide_bf16(torch) -> None:
    """Make torch's oneDNN bf16 query answer False in this process."""
    torch.ops.mkldnn._is_mkldnn_bf16_supported = lambda: False


def _install() -> None:
    import importlib.abc
    import importlib.util

    if "torch" in sys.modules:
        hide_bf16(sys.modules["torch"])
        return

    class _AfterTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "torch":
                return None
            sys.meta_path.remove(self)  # find torch the ordinary way, once
            spec = importlib.util.find_spec("torch")
            if spec is None or spec.loader is None:
                return spec
            run = spec.loader.exec_module

            def exec_module(module):
                run(module)
                hide_bf16(module)

            spec.loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _AfterTorch())


if os.environ.get(ENV) == "1":
    _install()
elif os.environ.get(ENV, "0") != "0":
    print(f"warning: {ENV}={os.environ[ENV]!r} ignored (give 1, or 0 for off)", file=sys.stderr)
