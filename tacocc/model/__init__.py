"""The TACOcc model's building blocks: image backbone (``resnet``), neck (``fpn``), losses (``losses``).

Import what you need from the module; this package imports nothing on its own.
"""
