"""Reduced-precision copies of an exported model: fp16 weights and activations (for GPUs with
fast half-precision math) and int8 dynamic quantisation (weights), torch-free.

Neither pays on the CPU of these machines (`bench/bench_precision.py`: fp16 is slower there,
int8 no faster, because the cost is in memory-bound pair tensors, not in the weights); fp16 is
what a CUDA deployment would try first. Inputs and outputs stay float32 (`keep_io_types`), so the
feature builder, the decoder and the service see the same model interface, and every riskscreen.*
metadata property is kept.
"""

from __future__ import annotations

from pathlib import Path

PRECISIONS: tuple[str, ...] = ("fp32", "fp16", "int8")


def convert(src: str | Path, dst: str | Path, precision: str) -> Path:
    """Write `src` at `precision` (fp32 = a plain copy) to `dst`; returns `dst`."""
    import shutil

    import onnx

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise FileNotFoundError(f"model {src} does not exist")
    dst.parent.mkdir(parents=True, exist_ok=True)
    if precision == "fp32":
        shutil.copyfile(src, dst)
    elif precision == "fp16":
        from onnxruntime.transformers.float16 import convert_float_to_float16

        model = onnx.load(str(src))
        half = convert_float_to_float16(model, keep_io_types=True)
        _keep_metadata(model, half)
        onnx.save(half, str(dst))
    else:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        model, quant = onnx.load(str(src)), onnx.load(str(dst))
        _keep_metadata(model, quant)
        onnx.save(quant, str(dst))
    return dst


def _keep_metadata(original, converted) -> None:
    """Copy the original's metadata properties onto the converted model (converters may drop them)."""
    have = {p.key for p in converted.metadata_props}
    for prop in original.metadata_props:
        if prop.key not in have:
            converted.metadata_props.add(key=prop.key, value=prop.value)
