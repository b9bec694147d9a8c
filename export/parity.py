"""The pass / fail rule and the one-line report of the torch vs onnxruntime parity check
(``export.onnx_export.parity`` computes it); torch-free, so the CLI can import it early."""
from __future__ import annotations

#: parity thresholds of ``superfusion export`` (max abs error of any output, argmax agreement)
PARITY_TOL = 1e-4
PARITY_AGREEMENT = 0.999
#: with torch's own envelope (``onnx_export.torch_envelope``): the exported graph may fall this
#: far below torch's own argmax agreement, and its errors may reach twice torch's
ENVELOPE_MARGIN = 0.01


def parity_line(rep: dict, threads, n_frames: int) -> str:
    errs = ", ".join(f"{k} {v:.2e}" for k, v in rep["max_abs_err"].items())
    return (f"parity torch vs onnxruntime ({n_frames} frames, threads {','.join(map(str, threads))}): "
            f"max abs err {errs}; argmax agreement {100 * rep['argmax_agreement']:.3f} %; "
            f"bit-identical repeats: {'yes' if rep['bit_identical'] else 'NO'}")


def parity_ok(rep: dict, tol: float, envelope: dict | None = None) -> bool:
    """Pass: bit-identical repeats, every error <= ``tol``, argmax agreement >= 99.9 %; with
    ``envelope`` (torch against itself: 1 vs N threads, oneDNN kernels on vs off), the error and agreement bounds
    widen to what torch's own noise reaches (twice its error; its agreement less
    ``ENVELOPE_MARGIN``), never tighter than without."""
    tol_ok = max(rep["max_abs_err"].values()) <= tol
    agree_ok = rep["argmax_agreement"] >= PARITY_AGREEMENT
    if envelope is not None:
        tol_ok = tol_ok or all(v <= max(tol, 2 * envelope["max_abs_err"].get(k, 0.0))
                               for k, v in rep["max_abs_err"].items())
        agree_ok = agree_ok or rep["argmax_agreement"] >= envelope["argmax_agreement"] - ENVELOPE_MARGIN
    return bool(rep["bit_identical"] and tol_ok and agree_ok)


def envelope_line(env: dict) -> str:
    errs = ", ".join(f"{k} {v:.2e}" for k, v in env["max_abs_err"].items())
    return (f"torch against itself (threads {env['threads'][0]} vs {env['threads'][1]}, oneDNN kernels on vs off): "
            f"max abs err {errs}; "
            f"argmax agreement {100 * env['argmax_agreement']:.3f} %")
