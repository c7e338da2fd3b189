"""The grasp service: FastAPI + ONNX Runtime + the numpy sampler. Imports ``core`` only,
never torch, ``model`` or ``export``. Built by the service issue."""
