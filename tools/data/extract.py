#!/usr/bin/env python3
"""Extract posed real-image scenes from git repositories into <out-root>/<scene>/.

Usage: extract.py <scene> <git-dir> <commit> <out-root>
  <git-dir> may be a bare clone or the .git of a normal clone; files are read with
  `git --git-dir=<git-dir> show <commit>:<path>`, so no checkout is needed.

A scene with poses in a NeRF `transforms.json` or an LLFF `poses_bounds.npy` gets
  images/    image files, undistorted where the camera has distortion, at most long_max px
  poses.txt  name fx fy cx cy r11..r33 t1 t2 t3   (world->camera, x_cam = R X + t, pinhole K
             for the image files as stored, pixels as OpenCV counts them: the centre of the
             top-left pixel is (0, 0), half a pixel from COLMAP's)
A scene with a COLMAP model gets images/ and sparse/0/ copied unchanged (corrmoe-launch dump
undistorts keypoints itself); where the repository lacks some of the model's images, sparse/0/
is the model as text without them. check.py then measures the poses against the images.
Needs numpy and opencv-python-headless.
"""
import io, json, os, subprocess, sys
import numpy as np
import cv2

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import colmap  # noqa: E402

class Repo:
    def __init__(self, gitdir, commit):
        self.gitdir, self.commit = gitdir, commit

    def show(self, path):
        r = subprocess.run(['git', '--git-dir', self.gitdir, 'show', f'{self.commit}:{path}'],
                           capture_output=True)
        if r.returncode != 0:
            raise FileNotFoundError(f'{path}: {r.stderr.decode().strip()}')
        return r.stdout

    def copy(self, path, dest):
        """The file at `path`, byte for byte, to `dest`."""
        with open(dest, 'wb') as f:
            f.write(self.show(path))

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


def c2w_to_Rt(m, opengl=True):
    """World->camera R, t of a camera-to-world matrix with OpenGL axes (NeRF's: x right, y up,
    z back) or, with opengl=False, OpenCV's (x right, y down, z forward)."""
    c2w = np.array(m, dtype=np.float64)[:3, :4].copy()
    if opengl:
        c2w[:, 1:3] *= -1
    Rc = c2w[:, :3]
    # re-orthonormalise (transforms.json stores ~1e-15 errors; scale-free anyway)
    U, _, Vt = np.linalg.svd(Rc); Rc = U @ Vt
    R = Rc.T; t = -R @ c2w[:, 3]
    return R, t


def save_poses(out, rows, corner=True):
    """corner: the principal points count pixels from the top-left corner (COLMAP's, NeRF's);
    False: from the top-left pixel's centre already (OpenCV's, as written)."""
    with open(os.path.join(out, 'poses.txt'), 'w') as f:
        f.write('# name fx fy cx cy r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3 '
                '(world->camera, x_cam = R X + t; pinhole; pixels as OpenCV counts them)\n')
        for name, K, R, t in rows:
            fx, fy, cx, cy = K
            shift = 0.5 if corner else 0.0
            vals = [fx, fy, cx - shift, cy - shift] + list(R.reshape(-1)) + list(t)
            f.write(name + ' ' + ' '.join('%.10g' % v for v in vals) + '\n')


# ---------------------------------------------------------------------------
def transforms_camera(j, frame):
    """fx fy cx cy, (k1 k2 p1 p2), (w, h) of a frame: its own entries, else the file's;
    focal from camera_angle_x where fl_x is absent."""
    g = lambda k, d=None: frame.get(k, j.get(k, d))
    W, H = int(g('w', g('width'))), int(g('h', g('height')))
    fx = g('fl_x')
    if fx is None:
        fx = 0.5 * W / np.tan(0.5 * g('camera_angle_x'))
    fy = g('fl_y', fx)
    cx, cy = g('cx', W / 2), g('cy', H / 2)
    dist = tuple(g(k, 0) for k in ('k1', 'k2', 'p1', 'p2'))
    return (fx, fy, cx, cy), dist, (W, H)


def scene_transforms(repo, out, tf_path, img_prefix, long_max, keep_every=1, out_ext=None,
                     opengl=True):
    j = json.loads(repo.show(tf_path))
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
        (fx, fy, cx, cy), dist, (W, H) = transforms_camera(j, fr)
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
        R, t = c2w_to_Rt(fr['transform_matrix'], opengl)
        rows.append((name, K2, R, t))
    save_poses(out, rows)
    return len(rows)


def scene_llff(repo, out, poses_path, img_dir, long_max=1600):
    """LLFF's poses_bounds.npy: per image (sorted names, as LLFF's loader pairs them) a 3x5
    [R | t | (h, w, f)] camera-to-world with columns (down, right, backwards), then near/far.
    The principal point is the image centre (LLFF keeps none)."""
    a = np.load(io.BytesIO(repo.show(poses_path)))
    names = sorted(n for n in repo.ls(img_dir) if n.lower().endswith(('.jpg', '.jpeg', '.png')))
    if len(names) != len(a):
        raise ValueError(f'{poses_path}: {len(a)} poses for {len(names)} images in {img_dir}')
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    rows = []
    for n, row in zip(names, a):
        m = row[:15].reshape(3, 5)
        H, W, f = m[:, 4]
        c2w = np.stack([m[:, 1], m[:, 0], -m[:, 2]], 1)   # -> OpenCV (right, down, forward)
        U, _, Vt = np.linalg.svd(c2w); c2w = U @ Vt
        R = c2w.T; t = -R @ m[:, 3]
        img = decode(repo.show(n))
        h, w = img.shape[:2]
        s = w / W
        ow, oh = target_size(w, h, long_max)
        img2, K2 = undistort_resize(img, (f * s, f * h / H, w / 2, h / 2), (0, 0, 0, 0), ow, oh)
        base = os.path.basename(n)
        write_image(os.path.join(out, 'images', base), img2, os.path.splitext(base)[1].lower())
        rows.append((base, K2, R, t))
    save_poses(out, rows)
    return len(rows)


def scene_colmap(repo, out, sparse_dir, img_dir):
    """The model and its images, byte for byte. Where the repository lacks some of the model's
    images, the model is written as text with only the images that are there."""
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    sparse_out = os.path.join(out, 'sparse', '0')
    kind = 'bin' if f'{sparse_dir}/images.bin' in repo.ls(sparse_dir) else 'txt'
    files = [f'{n}.{kind}' for n in ('cameras', 'images', 'points3D')]
    model = colmap.read(lambda n: repo.show(f'{sparse_dir}/{n}'), kind)
    present = {os.path.basename(n): n for n in repo.ls(img_dir)}
    kept = {i: im for i, im in model.images.items() if im.name in present}
    for im in kept.values():
        repo.copy(present[im.name], os.path.join(out, 'images', im.name))
    if len(kept) == len(model.images):
        os.makedirs(sparse_out, exist_ok=True)
        for fn in files:
            repo.copy(f'{sparse_dir}/{fn}', os.path.join(sparse_out, fn))
    else:
        print(f'  {len(model.images) - len(kept)} of the model\'s {len(model.images)} images are '
              f'not in {img_dir}; writing the model as text without them')
        model.images = kept
        colmap.write_text(model, sparse_out)
    return len(kept)


def scene_strecha(repo, out, scene_dir):
    """Strecha et al.'s ground truth as openMVG's SfM_quality_evaluation keeps it: per image
    `<name>.camera` beside it in gt_dense_cameras/: K (3 rows), distortion (none), R (3 rows,
    camera to world), the camera centre C, then width and height. World to camera is R^T and
    -R^T C. Images at full size (3072x2048); K taken as it stands (OpenCV's pixel centres, as
    openMVG reads it)."""
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    rows = []
    for n in sorted(n for n in repo.ls(f'{scene_dir}/images') if n.endswith('.jpg')):
        base = os.path.basename(n)
        v = np.array(repo.show(f'{scene_dir}/gt_dense_cameras/{base}.camera').split(), float)
        K, Rc, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
        U, _, Vt = np.linalg.svd(Rc); Rc = U @ Vt
        repo.copy(n, os.path.join(out, 'images', base))
        rows.append((base, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), Rc.T, -Rc.T @ C))
    save_poses(out, rows, corner=False)
    return len(rows)


def scene_middlebury(repo, out, par_path):
    """A Middlebury multi-view set: `<name>_par.txt`, a count and then per image its name, K,
    R and t (world to camera; P = K [R t], the origin at the top-left pixel), the images
    beside it. K taken as it stands, as the temple fixture's."""
    d = os.path.dirname(par_path)
    os.makedirs(os.path.join(out, 'images'), exist_ok=True)
    rows = []
    for line in repo.show(par_path).decode().splitlines()[1:]:
        v = line.split()
        if not v: continue
        a = np.array(v[1:], float)
        K, R, t = a[:9].reshape(3, 3), a[9:18].reshape(3, 3), a[18:21]
        repo.copy(f'{d}/{v[0]}', os.path.join(out, 'images', v[0]))
        rows.append((v[0], (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), R, t))
    save_poses(out, rows, corner=False)
    return len(rows)


def scene_pairs(repo, out, pairs_path, img_dir):
    """SuperGlue's pair lists (`name0 name1 rot0 rot1 K0 K1 T_0to1`, K for the images as
    stored): each pair becomes its own two-image scene, pair-NN/, the first camera at the origin,
    the second at T_0to1, so `dump --poses` over every pair-NN/poses.txt gives exactly the listed
    pairs. K taken as it stands (OpenCV's pixel centres, as SuperGlue's evaluation uses it)."""
    lines = [l.split() for l in repo.show(pairs_path).decode().splitlines() if l.strip()]
    for i, v in enumerate(lines):
        d = os.path.join(out, f'pair-{i:02d}')
        os.makedirs(d, exist_ok=True)
        K0, K1 = (np.array(v[k:k + 9], float).reshape(3, 3) for k in (4, 13))
        T = np.array(v[22:38], float).reshape(4, 4)
        rows = []
        for name, K, R, t in ((v[0], K0, np.eye(3), np.zeros(3)), (v[1], K1, T[:3, :3], T[:3, 3])):
            repo.copy(f'{img_dir}/{name}', os.path.join(d, name))
            rows.append((name, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), R, t))
        save_poses(d, rows, corner=False)
    return 2 * len(lines)


SCENES = {
    # scene: (function, kwargs)
    'fox': (scene_transforms, dict(tf_path='data/nerf/fox/transforms.json',
                                   img_prefix='data/nerf/fox/images/', long_max=1600)),
    'rooftop': (scene_transforms, dict(tf_path='transforms.json', img_prefix='',
                                       long_max=1600, keep_every=3)),
    'bird': (scene_colmap, dict(sparse_dir='sparse/0', img_dir='images')),
    'coke': (scene_colmap, dict(sparse_dir='colmap_sparse/0', img_dir='real_scene_data/coke/train')),
    'figurine': (scene_transforms, dict(tf_path='TensoRF/data/transforms.json',
                                        img_prefix='TensoRF/data/images/', long_max=1600)),
    'fruit': (scene_transforms, dict(tf_path='transforms.json', img_prefix='newfruit_small/',
                                     long_max=1600)),
    'mouse': (scene_colmap, dict(sparse_dir='sparse/0', img_dir='images')),
    'can': (scene_colmap, dict(sparse_dir='sparse/0', img_dir='images')),
    'plant': (scene_transforms, dict(tf_path='data/colmap_output/transforms.json',
                                     img_prefix='data/raw/', long_max=1600, keep_every=2,
                                     out_ext='.jpg', opengl=False)),
    'gum': (scene_transforms, dict(tf_path='real_scene_data/gum/transforms_train.json',
                                   img_prefix='real_scene_data/gum/train/', long_max=1600,
                                   keep_every=4)),
    'lockers': (scene_colmap, dict(sparse_dir='distorted/sparse/0', img_dir='input')),
    'juicebox': (scene_llff, dict(poses_path='poses_bounds.npy', img_dir='images')),
    # evaluation only (never trained on, never used for a choice)
    'fountain': (scene_strecha, dict(scene_dir='Benchmarking_Camera_Calibration_2008/fountain-P11')),
    'herzjesu': (scene_strecha, dict(scene_dir='Benchmarking_Camera_Calibration_2008/Herz-Jesus-P8')),
    'castle': (scene_strecha, dict(scene_dir='Benchmarking_Camera_Calibration_2008/castle-P19')),
    'entry': (scene_strecha, dict(scene_dir='Benchmarking_Camera_Calibration_2008/entry-P10')),
    'dino': (scene_middlebury, dict(par_path='dinoSparseRing/dinoSR_par.txt')),
    'scannet': (scene_pairs, dict(pairs_path='assets/scannet_sample_pairs_with_gt.txt',
                                  img_dir='assets/scannet_sample_images')),
}

if __name__ == '__main__':
    scene, gitdir, commit, root = sys.argv[1:5]
    fn, kw = SCENES[scene]
    out = os.path.join(root, scene)
    n = fn(Repo(gitdir, commit), out, **kw)
    print(scene, n, 'images ->', out)
