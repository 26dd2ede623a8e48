"""The synthetic world behind `data_prep.synthetic` (its CLI): one module a stage, in reading order.

- `style`: named looks (palettes, texture scales, densities, road markings).
- `textures`: tileable noise textures with mip levels, sampled in metres.
- `city`: the road grid and the boxes of every block (buildings, cars, poles, trees).
- `camera`: the KITTI-like rig (intrinsics, P0-P3, Tr, mounting height, frame rate).
- `drive`: the sequences and their car-like trajectories (route, lane path, speed, body motion).
- `render`: one camera pose -> an RGB image (ray casting, shading, fog, sky, sensor effects).
- `layout`: the KITTI files of a sequence (calib.txt, times.txt, camera-0 poses, PNGs).
- `generate`: resumable, atomic generation of a whole KITTI root on a pool of workers.
"""
