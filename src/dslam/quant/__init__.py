"""8-bit fixed point, as on the DPU: power-of-two scales, calibration, fine-tuning, ONNX export.

Every CNN that runs on the accelerator (the pose net, the place encoders) gets a brevitas
fixed-point twin (:mod:`dslam.quant.models`): 8-bit weights and activations, each tensor with one
power-of-two scale ``2**-f`` (its decimal point, ``f`` fractional bits), 32-bit biases. The host
parts (VLAD, PCA whitening, pose composition) stay in floating point.

* :mod:`dslam.quant.fixed_point`: the number format and the truncation-error search (Qiu et al.).
* :mod:`dslam.quant.calibrate`: each tensor's ``f`` from the float model on calibration frames.
* :mod:`dslam.quant.ptq`: post-training quantization to files (``dslam quantize place``, ``vo --ptq-only``).
* :mod:`dslam.quant.finetune`: fixed-point fine-tuning of the pose net (``dslam quantize vo``).
* :mod:`dslam.quant.depth`: post-training fixed point of the depth net (``dslam quantize depth``).
* :mod:`dslam.quant.export`: QCDQ ONNX (int8) and float ONNX; :mod:`dslam.runtime.models` runs them.
* :mod:`dslam.quant.bench`: fp32 against int8 latency (``dslam bench models``).

See ``docs/quant.md``.
"""
from dslam.quant.calibrate import calibrate, calibrate_encoder, calibrate_pose_net, calibration_batches, spread_frames
from dslam.quant.export import export_fp32_onnx, export_int8_onnx
from dslam.quant.fixed_point import FixedPointFormat, TruncationErrorSearch, best_fractional_bits, quantize_fixed_point
from dslam.quant.models import QuantEncoder, QuantPoseNet, apply_plan, load_quant_pose_net, save_quant_pose_net
from dslam.quant.plan import FixedPointPlan, TensorFixedPoint

__all__ = [
    "FixedPointFormat",
    "FixedPointPlan",
    "QuantEncoder",
    "QuantPoseNet",
    "TensorFixedPoint",
    "TruncationErrorSearch",
    "apply_plan",
    "best_fractional_bits",
    "calibrate",
    "calibrate_encoder",
    "calibrate_pose_net",
    "calibration_batches",
    "export_fp32_onnx",
    "export_int8_onnx",
    "load_quant_pose_net",
    "quantize_fixed_point",
    "save_quant_pose_net",
    "spread_frames",
]
