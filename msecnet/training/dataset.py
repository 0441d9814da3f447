"""Training data on the device (MSECNET.md §1, §4): the clouds of a PCPNet-layout list packed into one
tensor with offsets, an epoch sampler drawing patch centres uniformly over all their points, and
batches whose patches are all built by one kNN call on the device (no per-patch CPU work)."""
import math
import re

import torch

from .. import io
from ..data import pcpnet
from ..inference.estimate import normalised
from ..ops._checks import segment_offsets
from ..patches import PATCH_SIZE, extract_patches

TRAIN_LIST = "trainingset_whitenoise"
VAL_LIST = "validationset_whitenoise"
CENTERS_PER_EPOCH = 32000
_VARIANT_SUFFIX = re.compile(r"(_noise_white_[0-9.eE+-]+|_ddist_minmax(_layers)?)$")


def shape_of(cloud_name):
    """The shape a PCPNet cloud name samples: the name without its noise or density suffix."""
    return _VARIANT_SUFFIX.sub("", cloud_name)


def check_held_out(data_dir, train_names, val_names):
    """Validation must use held-out clouds of the training shapes: never a training cloud and never a
    shape of any test list in the data directory (model selection on test data would bias results)."""
    overlap = sorted(set(train_names) & set(val_names))
    if overlap:
        raise ValueError(f"validation clouds are also training clouds ({', '.join(overlap[:3])}...); use a "
                         "list of held-out clouds")
    for name, path in pcpnet.available_lists(data_dir).items():
        if name.startswith("testset"):
            test_shapes = {shape_of(n) for n in io.read_list(path)}
            leaked = sorted(n for n in val_names if shape_of(n) in test_shapes)
            if leaked:
                raise ValueError(f"validation clouds {', '.join(leaked[:3])} are shapes of the test list {name}; "
                                 "validate on held-out clouds of the training shapes, never on test shapes")


class PackedClouds:
    """Points and unit ground-truth normals of several clouds, concatenated on `device`, with int32
    `offsets` (cumulative ends) so the packed ops see each cloud as its own segment."""

    def __init__(self, names, points, normals, device):
        if not names:
            raise ValueError("no clouds given")
        sizes = [len(p) for p in points]
        self.names = list(names)
        # each cloud centred and scaled in float64 before float32, as inference does (`normalised`): the
        # raw float32 coordinates of a far-from-origin scan (UTM) merge points and garble its patches
        self.points = torch.cat([normalised(p, "cpu") for p in points]).to(device)
        self.normals = torch.cat([torch.as_tensor(n, dtype=torch.float32) for n in normals]).to(device)
        self.offsets = segment_offsets(sizes, device)
        self.num_points = sum(sizes)

    @classmethod
    def from_list(cls, data_dir, list_name, device, patch_size=PATCH_SIZE):
        names = io.read_list(pcpnet.list_path(data_dir, list_name))
        points, normals = [], []
        for name in names:
            shape = io.read_pcpnet_shape(data_dir, name, fields=("normals",))
            if shape.normals is None:
                raise FileNotFoundError(f"cloud {name!r} in {data_dir} has no .normals file; training needs "
                                        "ground-truth normals for every cloud of the list")
            if len(shape.points) < patch_size:
                raise ValueError(f"cloud {name!r} has {len(shape.points)} points but a patch needs {patch_size}")
            length = torch.linalg.vector_norm(torch.from_numpy(shape.normals), dim=1)
            if not bool((length > 1e-6).all()):
                bad = int((length <= 1e-6).nonzero()[0])
                raise ValueError(f"cloud {name!r}: the normal on line {bad + 1} of its .normals file has zero "
                                 "length; repair the file")
            points.append(shape.points)
            normals.append(torch.from_numpy(shape.normals) / length.unsqueeze(1))
        return cls(names, points, normals, device)

    def cloud_of(self, rows):
        """Index of the cloud each packed row belongs to."""
        return torch.searchsorted(self.offsets, rows.to(torch.int32), right=True)

    def patches(self, centers, patch_size=PATCH_SIZE):
        """Patches around `centers` (int64 packed rows, sorted so that they are grouped by cloud) in one
        kNN call: returns (xyz (B,k,3) model input, normals (B,k,3) in the patch frame, cloud ids)."""
        # sorted centres: the centres of clouds 0..i are those below cloud i's end (no host sync)
        center_offsets = torch.searchsorted(centers, self.offsets.to(centers.dtype)).to(torch.int32)
        patches = extract_patches(self.points, centers, patch_size, self.offsets, center_offsets)
        return patches.xyz, patches.to_frame(self.normals[patches.idx]), self.cloud_of(centers)


class EpochSampler:
    """Patch centres for every step: epoch e draws `centers_per_epoch` distinct rows uniformly over all
    points (a seeded torch.Generator, so an epoch is a pure function of (seed, e) on any machine); step
    p of the epoch takes the p-th global batch, of which rank r keeps its 1/world_size share. The state
    saved in checkpoints is (epoch, position). An epoch's centres are moved to `device` once, so a
    step's batch is sliced and sorted there."""

    def __init__(self, num_points, centers_per_epoch, batch_size, seed, rank=0, world_size=1, device="cpu"):
        if batch_size % world_size:
            raise ValueError(f"the global batch size {batch_size} must be divisible by the {world_size} processes")
        if centers_per_epoch < batch_size:
            raise ValueError(f"centers per epoch ({centers_per_epoch}) must be at least the batch size ({batch_size})")
        self.num_points, self.centers_per_epoch, self.batch_size = num_points, centers_per_epoch, batch_size
        self.seed, self.rank, self.world_size, self.device = seed, rank, world_size, torch.device(device)
        self.steps_per_epoch = centers_per_epoch // batch_size
        self.epoch, self.position = 0, 0
        self._cached = None

    def _epoch_centers(self, epoch):
        if self._cached is None or self._cached[0] != epoch:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            if self.centers_per_epoch <= self.num_points:
                centers = torch.randperm(self.num_points, generator=g)[:self.centers_per_epoch]
            else:  # a small data set: more centres than points, so draw with replacement
                centers = torch.randint(self.num_points, (self.centers_per_epoch,), generator=g)
            self._cached = (epoch, centers.to(self.device))
        return self._cached[1]

    def batch(self, epoch, position):
        """This rank's centres (sorted, i.e. grouped by cloud) for step `position` of `epoch`."""
        share = self.batch_size // self.world_size
        start = position * self.batch_size + self.rank * share
        return self._epoch_centers(epoch)[start:start + share].sort().values

    def next(self):
        """Centres of the next step; advances (epoch, position)."""
        centers = self.batch(self.epoch, self.position)
        self.position += 1
        if self.position == self.steps_per_epoch:
            self.epoch, self.position = self.epoch + 1, 0
        return centers

    def state_dict(self):
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed, "num_points": self.num_points,
                "centers_per_epoch": self.centers_per_epoch, "batch_size": self.batch_size}

    def load_state_dict(self, state):
        for key in ("seed", "num_points", "centers_per_epoch", "batch_size"):
            if state[key] != getattr(self, key):
                raise ValueError(f"the checkpoint was written with {key}={state[key]} but this run has "
                                 f"{getattr(self, key)}; resume with the same data and options")
        self.epoch, self.position = state["epoch"], state["position"]


class ValidationSet:
    """Fixed patches of held-out clouds: `num_patches` centres drawn once (fixed seed) uniformly over all
    their points, built once and kept on the device. Scored by mean loss and by the mean over clouds of
    the angle RMSE of the centre normals (the evaluation protocol of MSECNET.md §6)."""

    def __init__(self, clouds, num_patches, batch_size, patch_size=PATCH_SIZE, seed=0, rank=0, world_size=1):
        g = torch.Generator().manual_seed(seed)
        num_patches = min(num_patches, clouds.num_points)
        centers = torch.randperm(clouds.num_points, generator=g)[:num_patches].sort().values
        self.num_clouds = len(clouds.names)
        self.batches = []
        per_rank = math.ceil(num_patches / world_size)
        mine = centers[rank * per_rank:(rank + 1) * per_rank]
        for start in range(0, len(mine), batch_size):
            chunk = mine[start:start + batch_size].to(clouds.points.device)
            self.batches.append(clouds.patches(chunk, patch_size))

    @torch.no_grad()
    def evaluate(self, model, loss_fn, autocast):
        """Per-rank sums (loss·patches, patches, per-cloud Σθ², per-cloud counts) as one float64 tensor,
        so ranks can all-reduce it before `summarise`."""
        device = self.batches[0][0].device if self.batches else torch.device("cpu")
        loss_sum = torch.zeros((), dtype=torch.float64, device=device)
        count = torch.zeros((), dtype=torch.float64, device=device)
        sq = torch.zeros(self.num_clouds, dtype=torch.float64, device=device)
        per_cloud = torch.zeros(self.num_clouds, dtype=torch.float64, device=device)
        for xyz, gt, cloud in self.batches:
            with autocast():
                pred = model(xyz)
            pred = pred.float()
            loss_sum += loss_fn(pred, gt).double() * len(xyz)
            count += len(xyz)
            cos = torch.nn.functional.cosine_similarity(pred[:, 0], gt[:, 0], dim=-1, eps=1e-12).abs()
            theta = torch.rad2deg(torch.arccos(cos.clamp(0, 1))).double()
            sq.index_add_(0, cloud, theta * theta)
            per_cloud.index_add_(0, cloud, torch.ones_like(theta))
        return torch.cat([loss_sum.view(1), count.view(1), sq, per_cloud])

    def summarise(self, sums):
        loss_sum, count = float(sums[0]), float(sums[1])
        sq, per_cloud = sums[2:2 + self.num_clouds], sums[2 + self.num_clouds:]
        seen = per_cloud > 0
        rmse = (sq[seen] / per_cloud[seen]).sqrt()
        return {"val_loss": loss_sum / max(count, 1.0), "val_rmse_deg": float(rmse.mean()) if seen.any() else None}
