"""Inference: the application that turns images into fitted bodies, on the core only.

``images`` (``nbf fit``: reading, crops, the crop camera, batches, the files written),
``people`` (every person of an image or a video found by a detector, fitted with its 2D
keypoints), ``panels`` (the picture of one fit) and ``demo`` (``nbf demo``). Their documented
names ``nbf.infer``, ``nbf.infer_people``, ``nbf.panels`` and ``nbf.demo`` are these modules.
"""
