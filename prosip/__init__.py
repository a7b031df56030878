"""prosip: real-time full-body motion capture from six body-worn IMUs (ProSIP).

Package map (one stage of the data flow per sub-package):
    prosip              shared definitions: skeleton, rotations, data types, model I/O, contract
    prosip.motion       motion data in (BVH, ASF/AMC, AMASS, DIP-IMU, TotalCapture), body models, virtual IMUs
    prosip.models       the ProSIP network, training and ONNX export (torch; never imported at runtime)
    prosip.evaluation   the field's metrics and prosip-eval
    prosip.drivers      transports + protocols that yield Samples
    prosip.calibration  T-pose calibration: raw samples -> calibrated bone frames
    prosip.daemon       prosipd: frames -> calibration -> inference -> ZeroMQ
    prosip.clients      viewer, VMC output, motion export
    prosip.tools        simulators, benchmarks, renderers
"""

__version__ = "0.1.0"
