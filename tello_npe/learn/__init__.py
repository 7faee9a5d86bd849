"""D3QN / NPE-DRL learning: network, replay memory, training, evaluation, export (imports torch).

The flight never imports this package; it loads exported ONNX models through
`tello_npe.policy.runtime`.
"""
