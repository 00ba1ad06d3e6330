#!/usr/bin/env python3
"""Extract posed real-image scenes from git repositories into <out-root>/<scene>/.

Usage: extract.py <scene> <git-dir> <commit> <out-root>
  <git-dir> may be a bare clone or the .git of a normal clone; files are read with
  `git --git-dir=<git-dir> show <commit>:<path>`, so no checkout is needed.

A scene with poses in a NeRF `transforms.json` gets
  images/    image files, undistorted (the json's camera has distortion)
  poses.txt  name fx fy cx cy r11..r33 t1 t2 t3   (world->camera, x_cam = R X + t, pinhole K
             for the image files as stored, pixels as OpenCV counts them: the centre of the
             top-left pixel is (0, 0), half a pixel from COLMAP's)
A scene with a COLMAP model gets images/ and sparse/0/ copied unchanged (corrmoe-launch dump
undistorts keypoints itself). Needs numpy and opencv-python-headless.
"""
import json, os, subprocess, sys
import numpy as np
import cv2

class Repo:
    def __init__(self, gitdir, commit):
        self.gitdir, self.commit = gitdir, commit

    def show(self, path):
        r = subprocess.run(['git', '--git-dir', self.gitdir, 'show', f'{self.commit}:{path}'],
                           capture_output=True)
        if r.returncode != 0:
            raise FileNotFoundError(f'{path}: {r.stderr.decode().strip()}')
        return r.stdout

    def ls(self, under):
        r = subprocess.run(['git', '--git-dir', self.gitdir, 'ls-tree', '-r', '--name-only',
                            self.commit, '--', under], capture_output=True, text=True, check=True)
        return r.stdout.split()


def decode(b):
    im = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    if im is None: raise ValueError('cannot decode image')
    return im


def undistort_resize(img, K, dist, out_w, out_h):
    """Undistort (OpenCV radial-tangential k1,k2,p1,p2) keeping K, then resize to out_w x out_h.
    Returns image and the pinhole K of the output (pixel-corner convention)."""
    fx, fy, cx, cy = K
    h, w = img.shape[:2]
    k1, k2, p1, p2 = dist
    if any(abs(d) > 0 for d in dist):
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        x = (u - cx) / fx; y = (v - cy) / fy
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        mx = (xd * fx + cx - 0.5).astype(np.float32)
        my = (yd * fy + cy - 0.5).astype(np.float32)
        img = cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    sx, sy = out_w / w, out_h / h
    if (out_w, out_h) != (w, h):
        img = cv2.resize(img, (out_w, out_h), interpolation=cv2.INTER_AREA)
    return img, (fx * sx, fy * sy, cx * sx, cy * sy)


def target_size(w, h, long_max):
    s = min(1.0, long_max / max(w, h))
    return int(round(w * s)), int(round(h * s))


def write_image(path, img, ext):
    if ext == '.png':
        cv2.imwrite(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    else:
        cv2.imwrite(path, img, [cv2.IMWRITE_JPEG_QUALITY, 95])


def gl_c2w_to_Rt(m):
    c2w = np.array(m, dtype=np.float64)[:3, :4].copy()
    c2w[:, 1:3] *= -1                      # OpenGL (x right, y up, z back) -> OpenCV
    Rc = c2w[:, :3]
    # re-orthonormalise (transforms.json stores ~1e-15 errors; scale-free anyway)
    U, _, Vt = np.linalg.svd(Rc); Rc = U @ Vt
    R = Rc.T; t = -R @ c2w[:, 3]
    return R, t


def save_poses(out, rows):
    with open(os.path.join(out, 'poses.txt'), 'w') as f:
        f.write('# name fx fy cx cy r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3 '
                '(world->camera, x_cam = R X + t; pinhole; pixel-corner convention)\n')
        for name, K, R, t in rows:
            # COLMAP-derived principal points count pixels from the corner, OpenCV's from centres.
            fx, fy, cx, cy = K
            vals = [fx, fy, cx - 0.5, cy - 0.5] + list(R.reshape(-1)) + list(t)
            f.write(name + ' ' + ' '.join('%.10g' % v for v in vals) + '\n')


# ---------------------------------------------------------------------------
def scene_transforms(repo, out, tf_path, img_prefix, long_max, keep_every=1, out_ext=None):
    j = json.loads(repo.show(tf_path))
    W, H = int(j['w']), int(j['h'])
    fx = j.get('fl_x'); fy = j.get('fl_y', fx)
    cx = j.get('cx', W / 2); cy = j.get('cy', H / 2)
    dist = (j.get('k1', 0), j.get('k2', 0), j.get('p1', 0), j.get('p2', 0))
    frames = sorted(j['frames'], key=lambda f: f['file_path'])[::keep_every]
    rows = []
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    present = set(os.path.basename(p) for p in repo.ls(img_prefix or '.'))
    missing = [f['file_path'] for f in frames if os.path.basename(f['file_path']) not in present]
    if missing:
        print(f'  {len(missing)} frames listed in {tf_path} have no image in the repo; skipped:',
              ' '.join(os.path.basename(m) for m in missing))
    for fr in frames:
        base = os.path.basename(fr['file_path'])
        if base not in present: continue
        img = decode(repo.show(img_prefix + base))
        h, w = img.shape[:2]
        # images in the repo may be downscaled relative to w,h of the json
        s_x, s_y = w / W, h / H
        Ki = (fx * s_x, fy * s_y, cx * s_x, cy * s_y)
        ow, oh = target_size(w, h, long_max)
        img2, K2 = undistort_resize(img, Ki, dist, ow, oh)
        ext = out_ext or os.path.splitext(base)[1].lower()
        name = os.path.splitext(base)[0] + ext
        write_image(os.path.join(out, 'images', name), img2, ext)
        R, t = gl_c2w_to_Rt(fr['transform_matrix'])
        rows.append((name, K2, R, t))
    save_poses(out, rows)
    return len(rows)


def scene_colmap(repo, out, sparse_dir, img_dir):
    """The model and its images, byte for byte."""
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    os.makedirs(os.path.join(out, 'sparse', '0'), exist_ok=True)
    for fn in ('cameras.bin', 'images.bin', 'points3D.bin'):
        with open(os.path.join(out, 'sparse', '0', fn), 'wb') as f:
            f.write(repo.show(f'{sparse_dir}/{fn}'))
    names = [n for n in repo.ls(img_dir) if n.lower().endswith(('.jpg', '.jpeg', '.png'))]
    for n in names:
        with open(os.path.join(out, 'images', os.path.basename(n)), 'wb') as f:
            f.write(repo.show(n))
    return len(names)


SCENES = {
    # scene: (function, kwargs)
    'fox': (scene_transforms, dict(tf_path='data/nerf/fox/transforms.json',
                                   img_prefix='data/nerf/fox/images/', long_max=1600)),
    'rooftop': (scene_transforms, dict(tf_path='transforms.json', img_prefix='',
                                       long_max=1600, keep_every=3)),
    'bird': (scene_colmap, dict(sparse_dir='sparse/0', img_dir='images')),
    'coke': (scene_colmap, dict(sparse_dir='colmap_sparse/0', img_dir='real_scene_data/coke/train')),
}

if __name__ == '__main__':
    scene, gitdir, commit, root = sys.argv[1:5]
    fn, kw = SCENES[scene]
    out = os.path.join(root, scene)
    n = fn(Repo(gitdir, commit), out, **kw)
    print(scene, n, 'images ->', out)
