"""Reads a CT, renders a sweep of DRRs around it, saves them as PNGs.

    python nodes/python/examples/render_sweep.py [CT] [-o sweep.png] [--views 8]

CT: any volume drr reads (NIfTI .nii/.nii.gz, a DICOM series directory, MetaImage .mha/.mhd,
NRRD .nrrd/.nhdr); without one, the built-in thorax phantom. The views circle the volume's
centre at plastimatch's default geometry (SAD 1000 mm, SID 1500 mm, a 400 mm detector); the
PNGs are 16-bit, sharing one window (drr's writer: no Pillow needed).
"""
import argparse
import time

import drr


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ct", nargs="?", help="volume file or DICOM directory (default: the phantom)")
    ap.add_argument("-o", "--output", default="sweep.png", help="PNG name; views get 0000, 0001, ...")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--dim", type=int, default=256, help="detector pixels per side")
    a = ap.parse_args()

    vol = drr.Volume.read(a.ct) if a.ct else drr.Volume.phantom((128, 128, 96))
    print(vol)
    # The detector centred on the volume: the isocentre at its centre (world LPS mm).
    first = drr.ConeBeam(gantry_angle_deg=0, dim=(a.dim, a.dim), detector_size_mm=(400, 400),
                         isocenter_mm=vol.centre_mm)
    views = first.sweep(a.views)
    with drr.Renderer(vol, max_detector=(a.dim, a.dim)) as r:
        t = time.perf_counter()
        images = r.render_batch(views)  # (views, rows, cols) float32 line integrals
        took = time.perf_counter() - t
        print(f"{len(views)} views of {a.dim}x{a.dim} on {r.backend} {r.devices} in {took:.2f} s")
        print(drr.write_image(a.output, images))

        # Registration (issue 19) slots in here once drr.register lands, e.g.
        #   result = drr.register(r, target=images[1], view=views[1], init_pose=(2, 0, 0, 5, 0, 0))
        #   print(result.pose, result.metric)
        # Meanwhile a set of candidate poses renders as one batch:
        #   r.render_batch(views[1], [(rx, 0, 0, 0, 0, 0) for rx in (-2, -1, 0, 1, 2)])


if __name__ == "__main__":
    main()
