"""Training: the stages of MotoVLA and their checkpoints.

- ``stage0_data.py``  toy vision-language questions over rendered scenes; the vocabulary
- ``stage0_eval.py``  held-out accuracy of a stage-0 VLM, and the blind baseline
- ``stage0.py``       stage 0: pretrain the VLM (PaliGemma's pretraining, in miniature)
- ``vlm_report.py``   ``python -m minimotovla vlm-report``: the held-out table, a frozen-feature probe
- ``checkpoint.py``   save / load / check checkpoints (``weights_only=True``)
- ``cli.py``          ``python -m minimotovla train --stage N``

Stages 1 (3D dynamics from video) and 2 (actions) arrive here later.
"""
