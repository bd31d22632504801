"""The body phantom the peer scripts render: a simplified copy of drr's (body outline, fat,
lungs, spine) in 1/mm over drr bench's field of view (500 x 500 x 400 mm). The peers sample
every voxel whatever it holds, so their times do not depend on the content; the mean line
integral they print checks that they see the same body in the same geometry."""
import torch

MU_WATER = 0.0192
EXTENT_MM = (500.0, 500.0, 400.0)


def phantom(X, Y, Z, dtype, dev):
    """(Z, Y, X) tensor of attenuation in 1/mm on `dev`, and the voxel spacing (x, y, z) in mm."""
    sp = [e / n for e, n in zip(EXTENT_MM, (X, Y, Z))]
    vol = torch.empty((Z, Y, X), dtype=dtype, device=dev)
    x = (torch.arange(X, device=dev) - (X - 1) / 2) * sp[0]
    y = (torch.arange(Y, device=dev) - (Y - 1) / 2) * sp[1]
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    body = (xx / 170) ** 2 + (yy / 120) ** 2
    for k in range(Z):
        z = (k - (Z - 1) / 2) * sp[2]
        hu = torch.full_like(xx, 40.0)
        hu[body > 0.85] = -100.0
        for cx in (-75.0, 75.0):
            hu[((xx - cx) / 62) ** 2 + ((yy - 5) / 80) ** 2 + ((z - 10) / 135) ** 2 < 1] = -850.0
        rv = torch.sqrt(xx ** 2 + ((yy - 78) / 0.85) ** 2)
        hu[rv < 20] = 250.0
        hu[(rv < 20) & (rv > 17)] = 1100.0
        hu[(body > 1) | (abs(z) > 160)] = -1000.0
        vol[k] = (MU_WATER * (1 + hu / 1000)).clamp_min(0).to(dtype)
    return vol, sp


def world_from_index(shape, sp):
    """4x4 float64 map from voxel index (x, y, z) to mm, the volume centred on the origin."""
    Z, Y, X = shape
    m = torch.eye(4, dtype=torch.float64)
    m[0, 0], m[1, 1], m[2, 2] = sp
    m[:3, 3] = torch.tensor([-(X - 1) / 2 * sp[0], -(Y - 1) / 2 * sp[1], -(Z - 1) / 2 * sp[2]], dtype=torch.float64)
    return m
