"""The torch-free runtime a robot installs: the ONNX contract, the policy runtime (numpy and
onnxruntime), roll-outs of exported models, scores, goal tasks, the DDS and process helpers and the
bridge's transition message. The nodes import this package alone; it imports no other of the project."""
