"""Using trained policies outside training: export to ONNX / TorchScript and a run's summary.

:func:`sensorppo.load` (in :mod:`sensorppo.policy`) gives a policy that acts on raw observations;
:mod:`~sensorppo.deploy.export` writes its step as a standalone model, :mod:`~sensorppo.deploy.steps`
holds export-friendly single steps of the encoders that need them, :mod:`~sensorppo.deploy.info` the
``sensorppo info`` summary. Nothing is imported here, so importing the package stays cheap.
"""
