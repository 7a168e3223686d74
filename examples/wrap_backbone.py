"""Drop-in use of fopasm.wrap on a timm backbone: light-field views in, the decoder's four maps out.

Run: python examples/wrap_backbone.py [adapter_path]
"""

import sys

import timm
import torch

from fopasm.adapters import freeze_backbone, print_trainable_parameters, save_adapter
from fopasm.wrap import wrap

torch.set_num_threads(1)
backbone = timm.create_model("pvt_v2_b0", num_classes=0)  # pretrained=True loads as usual
model = freeze_backbone(wrap(backbone, num_views=5, aux_path="downsample"))
print_trainable_parameters(model)

views = torch.rand(2, 5, 3, 128, 160)  # (b, s, 3, h, w), view 0 is the center
out = model(views)
print([tuple(f.shape) for f in out.center])  # what a decoder on the backbone's four maps takes

# one training step: task loss on .center plus the subspace regularization
head = torch.nn.Conv2d(out.center[0].shape[1], 1, 1)
optim = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad] + list(head.parameters()), lr=1e-3)
loss = head(out.center[0]).sigmoid().mean() + out.reg_loss
loss.backward()
optim.step()

print("adapter file:", save_adapter(model, sys.argv[1] if len(sys.argv) > 1 else "pvt_v2_b0_fopasm.safetensors"))
backbone = model.unwrap()  # the untouched backbone, its state_dict keys unchanged
