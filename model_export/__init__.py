"""Training-side package: synthetic world, dataset, torch model, baselines, evaluation, ONNX export."""
