"""The pass / fail rule and the one-line report of the torch vs onnxruntime parity check
(``export.onnx_export.parity`` computes it); torch-free, so the CLI can import it early."""
from __future__ import annotations

#: parity thresholds of ``superfusion export`` (max abs error of any output, argmax agreement)
PARITY_TOL = 1e-4
PARITY_AGREEMENT = 0.999


def parity_line(rep: dict, threads, n_frames: int) -> str:
    errs = ", ".join(f"{k} {v:.2e}" for k, v in rep["max_abs_err"].items())
    return (f"parity torch vs onnxruntime ({n_frames} frames, threads {','.join(map(str, threads))}): "
            f"max abs err {errs}; argmax agreement {100 * rep['argmax_agreement']:.3f} %; "
            f"bit-identical repeats: {'yes' if rep['bit_identical'] else 'NO'}")


def parity_ok(rep: dict, tol: float) -> bool:
    return (rep["bit_identical"] and max(rep["max_abs_err"].values()) <= tol
            and rep["argmax_agreement"] >= PARITY_AGREEMENT)
