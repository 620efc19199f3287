"""Sparse TSDF volume: exact answers on synthetic planes, mergeability, backends, save/load."""

from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest
import torch

from insitu.capture import CaptureOptions, open_capture
from insitu.capture.frame import Frame
from insitu.errors import ConfigError, ShapeError
from insitu.fusion import ChannelSpec, FusionConfig, Volume, load_volume, save_volume
from insitu.fusion.channels import POOLED_RTOL
from insitu.models.base import FeatureMap
from insitu.scene import extract_mesh

K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def plane_frame(z: float, *, T=None, color=(128, 64, 32), index=0) -> Frame:
    """A 64x48 camera looking along +z at a fronto-parallel plane at depth ``z``."""
    return Frame(
        rgb=np.broadcast_to(np.array(color, np.uint8), (48, 64, 3)).copy(),
        depth=np.full((48, 64), z, np.float32),
        K_depth=K,
        K_color=K,
        T_world_cam=np.eye(4) if T is None else T,
        timestamp=0.0,
        index=index,
    )


def translated(x: float, y: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, 0)
    return T


def dense(vol: Volume) -> dict[tuple[int, int, int], tuple[float, float]]:
    """{voxel coordinate: (tsdf_sum, weight)} of observed voxels, for backend-free comparison."""
    coords = vol.voxel_coords().reshape(-1, 3).cpu().numpy()
    s = vol.tsdf_sum.reshape(-1).cpu().numpy()
    w = vol.weight.reshape(-1).cpu().numpy()
    return {tuple(c): (a, b) for c, a, b in zip(coords, s, w, strict=True) if b > 0}


class TestPlane:
    @pytest.mark.parametrize("z", [0.5, 1.0, 1.37])
    def test_mesh_lies_at_the_plane_depth(self, z):
        vol = Volume(FusionConfig(voxel_size_m=0.01), device="cpu")
        vol.integrate(plane_frame(z))
        mesh = extract_mesh(vol)
        assert mesh.n_faces > 1000
        assert np.abs(mesh.vertices[:, 2] - z).max() < 0.01  # within one voxel
        # Faces point back at the camera (free space side).
        assert mesh.to_trimesh().face_normals[:, 2].mean() < -0.99

    def test_tsdf_values_are_truncated_signed_distances(self):
        cfg = FusionConfig(voxel_size_m=0.01, trunc_voxels=3)
        vol = Volume(cfg, device="cpu")
        vol.integrate(plane_frame(1.0))
        coords = vol.voxel_coords().reshape(-1, 3).numpy()
        tsdf = vol.tsdf().reshape(-1).numpy()
        w = vol.weight.reshape(-1).numpy()
        on_axis = (coords[:, 0] == 0) & (coords[:, 1] == 0) & (w > 0)
        zs = coords[on_axis, 2] * 0.01
        expected = np.clip((1.0 - zs) / cfg.trunc_m, None, 1.0)
        np.testing.assert_allclose(tsdf[on_axis], expected, atol=1e-5)
        assert zs.max() <= 1.0 + cfg.trunc_m + 1e-6  # nothing integrated behind the band
        assert np.all(tsdf[on_axis][zs < 1.0 - cfg.trunc_m] == 1.0)  # free space in front

    def test_voxel_coords_of_flat_indices(self):
        vol = Volume(FusionConfig(voxel_size_m=0.01), device="cpu")
        vol.integrate(plane_frame(1.0))
        flat = torch.tensor([0, 7, vol.nvox + 3, vol.n_voxels - 1])
        want = vol.voxel_coords().reshape(-1, 3)[flat]
        torch.testing.assert_close(vol.voxel_coords_of(flat), want)
        torch.testing.assert_close(vol.flat_index(want), flat)

    def test_mesh_stays_inside_what_was_seen(self):
        vol = Volume(FusionConfig(voxel_size_m=0.01), device="cpu")
        vol.integrate(plane_frame(1.0))
        mesh = extract_mesh(vol)
        half_w = 32 / 100 * 1.0  # frustum half-width at 1 m
        assert np.abs(mesh.vertices[:, 0]).max() <= half_w + 0.02

    def test_colour_is_the_observed_colour(self):
        vol = Volume(FusionConfig(voxel_size_m=0.01), device="cpu")
        vol.integrate(plane_frame(1.0, color=(10, 200, 90)))
        mesh = extract_mesh(vol)
        assert np.abs(mesh.colors.astype(int) - [10, 200, 90]).max() <= 1


class TestMerge:
    def test_two_halves_merge_into_the_whole(self, redkitchen):
        frames = list(open_capture(redkitchen, CaptureOptions(max_frames=6, stride=5)))
        cfg = FusionConfig(voxel_size_m=0.04)
        whole = Volume(cfg, device="cpu")
        a, b = Volume(cfg, device="cpu"), Volume(cfg, device="cpu")
        for i, f in enumerate(frames):
            whole.integrate(f)
            (a if i % 2 else b).integrate(f)
        a.merge_(b)
        da, dw = dense(a), dense(whole)
        assert da.keys() == dw.keys()
        got = np.array([da[k] for k in dw])
        want = np.array([dw[k] for k in dw])
        np.testing.assert_allclose(got, want, atol=1e-4)
        assert a.frames_integrated == whole.frames_integrated
        # The camera sums behind the gravity prior merge by addition too, as arrays also.
        np.testing.assert_allclose(a.view_down_sum, whole.view_down_sum, atol=1e-9)
        np.testing.assert_allclose(a.view_origin_sum, whole.view_origin_sum, atol=1e-9)
        header, _ = Volume.from_arrays(*b.to_arrays()).merge_arrays_(*b.to_arrays()).to_arrays()
        np.testing.assert_allclose(header["view_down_sum"], 2 * b.view_down_sum)

    def test_merge_rejects_other_voxel_size(self):
        with pytest.raises(ConfigError, match="cannot merge"):
            Volume(FusionConfig(voxel_size_m=0.04)).merge_(Volume(FusionConfig(voxel_size_m=0.02)))


class TestChannels:
    @pytest.mark.parametrize("pooled", [False, True])
    def test_extra_channel_running_average(self, pooled):
        spec = ChannelSpec("feat", 5, pooled=pooled)
        cfg = FusionConfig(voxel_size_m=0.02, channel_cell_m=0)  # a row per voxel
        vol = Volume(cfg, channels=(spec,), device="cpu")
        for value in (1.0, 3.0):
            fmap = FeatureMap.regular(torch.full((6, 8, 5), value), (48, 64))
            vol.integrate(plane_frame(1.0), maps={"feat": fmap})
        flat = torch.arange(vol.n_voxels)
        mean, w = vol.channels["feat"].mean(flat)
        sampled = w > 0
        assert int(sampled.sum()) > 100
        torch.testing.assert_close(mean[sampled], torch.full_like(mean[sampled], 2.0))
        assert torch.all(w[sampled] == 2)

    def test_pooled_channel_stores_only_band_voxels(self):
        spec = ChannelSpec("feat", 64, pooled=True)
        vol = Volume(FusionConfig(voxel_size_m=0.02), channels=(spec,), device="cpu")
        fmap = FeatureMap.regular(torch.ones(6, 8, 64), (48, 64))
        vol.integrate(plane_frame(1.0), maps={"feat": fmap})
        assert 0 < vol.channels["feat"].n_rows < vol.n_voxels / 4

    def test_pooled_channel_matches_dense_while_rows_grow(self):
        # The same map fused into a pooled and a dense channel must give every voxel the same
        # weights and, to the pooled channel's fp16 precision, means, also when the pooled
        # rows run out in the middle of a frame (each frame sees a new strip of the plane, so
        # new rows are needed every frame).
        specs = (ChannelSpec("pooled", 2, pooled=True), ChannelSpec("dense", 2))
        cfg = FusionConfig(voxel_size_m=0.005, channel_cell_m=0)  # a row per voxel
        vol = Volume(cfg, channels=specs, device="cpu")
        rng = np.random.default_rng(0)
        for i in range(8):
            values = torch.from_numpy(rng.random((6, 8, 2), dtype=np.float32))
            fmap = FeatureMap.regular(values, (48, 64))
            vol.integrate(
                plane_frame(1.0, T=translated(0.15 * i), index=i),
                maps={"pooled": fmap, "dense": fmap},
            )
        assert vol.channels["pooled"].n_rows > 2 * 4096  # grew several times
        flat = torch.arange(vol.n_voxels)
        pooled_mean, pooled_w = vol.channels["pooled"].mean(flat)
        dense_mean, dense_w = vol.channels["dense"].mean(flat)
        torch.testing.assert_close(pooled_w, dense_w)
        torch.testing.assert_close(pooled_mean, dense_mean, rtol=0, atol=POOLED_RTOL)

    @pytest.mark.parametrize("backend", ["numba", "torch"])
    def test_pooled_cells_hold_the_average_of_their_voxels(self, backend):
        # At 2 cm a pooled channel keeps one row per 2^3-voxel cell (4 cm, what the encoders
        # resolve): every voxel of a cell reads the cell's mean, which is the weighted average
        # of all samples its voxels received (a dense channel's sums added over the cell).
        cfg = FusionConfig(voxel_size_m=0.02)
        assert cfg.channel_cell_voxels == 2
        specs = (ChannelSpec("pooled", 2, pooled=True), ChannelSpec("dense", 2))
        vol = Volume(cfg, channels=specs, device="cpu", backend=backend)
        rng = np.random.default_rng(3)
        for i in range(4):
            values = torch.from_numpy(rng.random((6, 8, 2), dtype=np.float32))
            fmap = FeatureMap.regular(values, (48, 64))
            vol.integrate(
                plane_frame(1.0 + 0.01 * i, T=translated(0.05 * i), index=i),
                maps={"pooled": fmap, "dense": fmap},
            )
        coords = vol.voxel_coords().reshape(-1, 3)
        cell = torch.div(coords, 2, rounding_mode="floor")
        _, cell_id = torch.unique(cell, dim=0, return_inverse=True)
        dense = vol.channels["dense"]
        n_cells = int(cell_id.max()) + 1
        w_cell = torch.zeros(n_cells).index_add_(0, cell_id, dense.w[: vol.n_voxels])
        s_cell = torch.zeros(n_cells, 2).index_add_(0, cell_id, dense.sum[: vol.n_voxels])
        mean, w = vol.channels["pooled"].mean(torch.arange(vol.n_voxels))
        sampled = w > 0
        assert int(sampled.sum()) > 100
        torch.testing.assert_close(w[sampled], w_cell[cell_id][sampled])
        expected = s_cell[cell_id][sampled] / w_cell[cell_id][sampled, None]
        torch.testing.assert_close(mean[sampled], expected, rtol=0, atol=POOLED_RTOL)
        # A row per cell: about an eighth of the rows a voxel each would take.
        per_voxel = Volume(FusionConfig(voxel_size_m=0.02, channel_cell_m=0), channels=specs[:1])
        for i in range(4):
            fmap = FeatureMap.regular(torch.ones(6, 8, 2), (48, 64))
            per_voxel.integrate(
                plane_frame(1.0 + 0.01 * i, T=translated(0.05 * i), index=i),
                maps={"pooled": fmap},
            )
        assert vol.channels["pooled"].n_rows < per_voxel.channels["pooled"].n_rows / 3

    @pytest.mark.parametrize(
        ("voxel", "block", "cell_m", "expected"),
        [(0.04, 8, 0.04, 1), (0.03, 8, 0.04, 1), (0.02, 8, 0.04, 2), (0.01, 8, 0.04, 4),
         (0.005, 8, 0.04, 8), (0.005, 4, 0.04, 4), (0.02, 8, 0.0, 1)],
    )  # fmt: skip
    def test_cell_size_follows_the_voxel(self, voxel, block, cell_m, expected):
        cfg = FusionConfig(voxel_size_m=voxel, block_voxels=block, channel_cell_m=cell_m)
        assert cfg.channel_cell_voxels == expected

    def test_volumes_saved_before_cells_keep_a_row_per_voxel(self):
        spec = ChannelSpec("feat", 3, pooled=True)
        vol = Volume(FusionConfig(voxel_size_m=0.02, channel_cell_m=0), channels=(spec,))
        vol.integrate(
            plane_frame(1.0), maps={"feat": FeatureMap.regular(torch.rand(6, 8, 3), (48, 64))}
        )
        header, arrays = vol.to_arrays()
        del header["config"]["channel_cell_m"]  # as written by earlier versions
        back = Volume.from_arrays(header, arrays)
        assert back.config.channel_cell_voxels == 1
        assert header["format_version"] == 1  # rows per voxel: readable by earlier versions
        cells = Volume(FusionConfig(voxel_size_m=0.02), channels=(spec,))
        cells.integrate(
            plane_frame(1.0), maps={"feat": FeatureMap.regular(torch.rand(6, 8, 3), (48, 64))}
        )
        assert cells.to_arrays()[0]["format_version"] == 3  # earlier readers refuse it
        flat = torch.arange(vol.n_voxels)
        torch.testing.assert_close(
            back.channels["feat"].mean(flat), vol.channels["feat"].mean(flat)
        )
        with pytest.raises(ConfigError, match="cells of 2 and 1 voxels"):
            Volume(FusionConfig(voxel_size_m=0.02), channels=(spec,)).merge_arrays_(header, arrays)

    @pytest.mark.parametrize("backend", ["numba", "torch"])
    def test_pooled_fp16_means_stay_near_the_float32_average(self, backend):
        # Hundreds of frames of noisy values (a surface seen all along a scan): every fp16
        # running mean stays within POOLED_RTOL of the exact average, with no drift.
        spec = ChannelSpec("feat", 4, pooled=True)
        vol = Volume(
            FusionConfig(voxel_size_m=0.04), channels=(spec,), device="cpu", backend=backend
        )
        rng = np.random.default_rng(1)
        centre = np.array([0.9, 0.3, -0.05, 0.002], np.float32)
        total = np.zeros(4)
        for _ in range(400):
            value = centre + rng.normal(0, 0.05, 4).astype(np.float32)
            total += value
            fmap = FeatureMap.regular(torch.from_numpy(np.tile(value, (6, 8, 1))), (48, 64))
            vol.integrate(plane_frame(1.0), maps={"feat": fmap})
        mean, w = vol.channels["feat"].mean(torch.arange(vol.n_voxels))
        sampled = mean[w > 0].double().numpy()
        assert len(sampled) > 50
        np.testing.assert_allclose(
            sampled, np.broadcast_to(total / 400, sampled.shape), atol=POOLED_RTOL
        )
        assert vol.channels["feat"].means.dtype == torch.float16

    def test_map_width_is_checked(self):
        vol = Volume(channels=(ChannelSpec("feat", 5),), device="cpu")
        with pytest.raises(ShapeError, match="expected 5 channels"):
            vol.integrate(
                plane_frame(1.0), maps={"feat": FeatureMap.regular(torch.ones(2, 2, 4), (48, 64))}
            )

    def test_bilinear_sampling_at_true_cell_positions(self):
        # A map whose value is the cell's x position: the fused value must be the voxel's
        # projected column, wherever the cells are placed.
        spec = ChannelSpec("ux", 1)
        vol = Volume(FusionConfig(voxel_size_m=0.01), channels=(spec,), device="cpu")
        x = torch.tensor([0.0, 10.0, 40.0, 63.0])  # uneven cell centres
        fmap = FeatureMap(
            x.reshape(1, 4, 1).expand(3, 4, 1).contiguous(),
            x,
            torch.tensor([0.0, 20.0, 47.0]),
            (48, 64),
        )
        vol.integrate(plane_frame(1.0), maps={"ux": fmap})
        coords = vol.voxel_coords().reshape(-1, 3)
        mean, w = vol.channels["ux"].mean(torch.arange(vol.n_voxels))
        ok = w > 0
        c = coords[ok].double() * 0.01
        u = 100 * c[:, 0] / c[:, 2] + 31.5
        inside = (u >= 0) & (u <= 63)  # beyond the outer cell centres the map is clamped
        assert int(inside.sum()) > 1000
        torch.testing.assert_close(mean[ok, 0].double()[inside], u[inside], atol=1e-3, rtol=0)


class TestBackends:
    def test_torch_backend_matches_numba(self, redkitchen):
        frames = list(open_capture(redkitchen, CaptureOptions(max_frames=3, stride=10)))
        cfg = FusionConfig(voxel_size_m=0.04)
        vn = Volume(cfg, device="cpu", backend="numba")
        vt = Volume(cfg, device="cpu", backend="torch")
        for f in frames:
            vn.integrate(f)
            vt.integrate(f)
        dn, dt = dense(vn), dense(vt)
        common = dn.keys() & dt.keys()
        assert len(common) > 0.99 * max(len(dn), len(dt))
        a = np.array([dn[k] for k in common])
        b = np.array([dt[k] for k in common])
        assert np.mean(np.abs(a - b) > 1e-3) < 0.002  # float32 vs float64 rounding at pixel edges
        mn, mt = extract_mesh(vn), extract_mesh(vt)
        assert abs(mn.n_faces - mt.n_faces) < 0.01 * mn.n_faces
        # Colour: fused inside the numba TSDF kernel, by the channel in the torch path.
        coords = vn.voxel_coords().reshape(-1, 3)
        flat_t = vt.flat_index(coords)
        mean_n, w_n = vn.channels["color"].mean(torch.arange(vn.n_voxels))
        both = (w_n > 0) & (flat_t >= 0)
        mean_t, w_t = vt.channels["color"].mean(flat_t[both])
        seen = w_t > 0
        assert int(seen.sum()) > 0.99 * int(both.sum())
        diff = (mean_n[both][seen] - mean_t[seen]).abs()
        assert float((diff > 1.0).float().mean()) < 0.002  # rounding at pixel edges only

    @pytest.mark.gpu
    def test_cuda_matches_cpu(self, redkitchen):
        frames = list(open_capture(redkitchen, CaptureOptions(max_frames=3, stride=10)))
        vc = Volume(FusionConfig(), device="cpu")
        vg = Volume(FusionConfig(), device="cuda")
        for f in frames:
            vc.integrate(f)
            vg.integrate(f)
        dc, dg = dense(vc), dense(vg)
        common = dc.keys() & dg.keys()
        assert len(common) > 0.99 * len(dc)


class TestIO:
    @pytest.mark.parametrize(("pooled", "compact"), [(False, False), (True, False), (True, True)])
    def test_save_load_round_trip(self, tmp_path, pooled, compact):
        spec = ChannelSpec("feat", 4, pooled=pooled)
        vol = Volume(
            FusionConfig(voxel_size_m=0.02), channels=(ChannelSpec("color", 3), spec), device="cpu"
        )
        fmap = FeatureMap.regular(torch.rand(6, 8, 4), (48, 64))
        vol.integrate(plane_frame(1.0), maps={"feat": fmap})
        vol.integrate(plane_frame(1.2, T=translated(0.3)), maps={"feat": fmap})
        save_volume(vol, tmp_path / "v", compact=compact)
        back = load_volume(tmp_path / "v")
        assert back.n_blocks == vol.n_blocks
        torch.testing.assert_close(back.tsdf_sum, vol.tsdf_sum)  # geometry: exact either way
        flat = torch.arange(vol.n_voxels)
        torch.testing.assert_close(
            back.channels["color"].mean(flat), vol.channels["color"].mean(flat)
        )
        # Pooled means are fused as fp16: both layouts give them back exactly (compact as
        # stored, sums divided by their weights round back to the same fp16 values).
        (m0, w0), (m1, w1) = vol.channels["feat"].mean(flat), back.channels["feat"].mean(flat)
        torch.testing.assert_close(m1, m0, rtol=0, atol=0)
        torch.testing.assert_close(w1, w0, rtol=0, atol=0)
        # Integration continues after loading (the index is rebuilt).
        np.testing.assert_array_equal(back.view_down_sum, vol.view_down_sum)
        np.testing.assert_array_equal(back.view_origin_sum, vol.view_origin_sum)
        back.integrate(plane_frame(1.0), maps={"feat": fmap})
        assert back.frames_integrated == 3

    def test_compact_is_smaller_and_compressed(self, redkitchen, tmp_path):
        frames = list(open_capture(redkitchen, CaptureOptions(max_frames=2, stride=20)))
        spec = ChannelSpec("feat", 64, pooled=True)
        vol = Volume(FusionConfig(voxel_size_m=0.04), channels=(ChannelSpec("color", 3), spec))
        fmap = FeatureMap.regular(
            torch.nn.functional.normalize(torch.rand(15, 20, 64), dim=-1), (480, 640)
        )
        for f in frames:
            vol.integrate(f, maps={"feat": fmap})
        exact = (save_volume(vol, tmp_path / "exact") / "volume.npz").stat().st_size
        compact = (
            (save_volume(vol, tmp_path / "compact", compact=True) / "volume.npz").stat().st_size
        )
        assert compact < 0.5 * exact
        with zipfile.ZipFile(tmp_path / "compact" / "volume.npz") as z:
            kinds = {i.filename: i.compress_type for i in z.infolist()}
        # fp16 means barely deflate: stored; geometry, colour and weights are compressed.
        assert kinds.pop("feat.mean.npy") == zipfile.ZIP_STORED
        assert set(kinds.values()) == {zipfile.ZIP_DEFLATED} and "tsdf_sum.npy" in kinds

    def test_load_rejects_garbage(self, tmp_path):
        from insitu.errors import InsituError

        (tmp_path / "volume.json").write_text("{not json")
        (tmp_path / "volume.npz").write_bytes(b"zz")
        with pytest.raises(InsituError, match=r"volume\.json"):
            load_volume(tmp_path)


def test_incremental_without_bounds():
    vol = Volume(FusionConfig(voxel_size_m=0.02), device="cpu")
    vol.integrate(plane_frame(1.0))
    n = vol.n_blocks
    before = vol.tsdf_sum.clone()
    vol.integrate(plane_frame(1.0, T=translated(25.0, -40.0)))  # far away: new blocks only
    assert vol.n_blocks > n
    torch.testing.assert_close(vol.tsdf_sum[:n], before)
    assert vol.block_coords[n:, 0].min() * 0.16 > 24


def test_growing_and_dropping_the_frame_buffers_fuse_the_same_volume():
    # Blocks added over several frames (capacity grown, spare rows never written) and the
    # per-frame buffers dropped between frames: the same sums as one run through.
    frames = [plane_frame(1.0), plane_frame(1.0, T=translated(25.0, -40.0)), plane_frame(1.2)]
    ref = Volume(FusionConfig(voxel_size_m=0.02), device="cpu")
    vol = Volume(FusionConfig(voxel_size_m=0.02), device="cpu")
    for f in frames:
        ref.integrate(f)
        vol.integrate(f)
        vol.drop_scratch()
    assert vol._cap > vol.n_blocks  # spare capacity, zero where no frame wrote
    assert not vol._tsdf_sum[vol.n_blocks :].any() and not vol._weight[vol.n_blocks :].any()
    torch.testing.assert_close(vol.tsdf_sum, ref.tsdf_sum, rtol=0, atol=0)
    torch.testing.assert_close(vol.weight, ref.weight, rtol=0, atol=0)


def test_a_released_volume_holds_nothing_and_refuses_frames():
    from insitu.errors import InsituError

    vol = Volume(FusionConfig(voxel_size_m=0.02), device="cpu")
    vol.integrate(plane_frame(1.0))
    vol.release_geometry()
    assert vol.n_blocks == 0 and vol.nbytes() == 0 and vol.frames_integrated == 1
    with pytest.raises(InsituError, match="released"):
        vol.integrate(plane_frame(1.0))


def test_real_frames_make_a_plausible_mesh(redkitchen):
    reader = open_capture(redkitchen, CaptureOptions(max_frames=4, stride=20))
    vol = Volume(FusionConfig(voxel_size_m=0.04), device="cpu")
    for f in reader:
        vol.integrate(f)
    mesh = extract_mesh(vol)
    assert mesh.n_faces > 2000
    extent = mesh.vertices.max(0) - mesh.vertices.min(0)
    assert np.all(extent > 0.5) and np.all(extent < 10)


class TestViewWeights:
    def test_uniform_is_one_per_view(self):
        vol = Volume(FusionConfig(voxel_size_m=0.02), device="cpu")
        vol.integrate(plane_frame(1.0))
        w = vol.weight[vol.weight > 0]
        assert torch.all(w == 1)

    def test_quality_downweights_grazing_and_far_views(self):
        from insitu.fusion.weights import view_weights

        # A floor seen at a grazing angle: depth grows quickly with image row.
        rows = np.arange(48, dtype=np.float32)[:, None]
        slanted = np.broadcast_to(1.0 + 0.05 * rows, (48, 64)).astype(np.float32)
        w_flat = view_weights(np.full((48, 64), 1.0, np.float32), K, mode="quality")
        w_slant = view_weights(slanted, K, mode="quality")
        w_far = view_weights(np.full((48, 64), 3.0, np.float32), K, mode="quality")
        inner = (slice(2, -2), slice(2, -2))
        # A fronto-parallel plane is seen at the angle of each pixel's ray.
        u = (np.arange(64) - K[0, 2]) / K[0, 0]
        v = (np.arange(48) - K[1, 2]) / K[1, 1]
        cos = 1 / np.sqrt(1 + u[None, :] ** 2 + v[:, None] ** 2)
        np.testing.assert_allclose(w_flat[inner], cos[inner], atol=1e-3)
        assert w_slant[inner].mean() < 0.5 * w_flat[inner].mean()
        np.testing.assert_allclose(w_far[inner], cos[inner] / 9, atol=1e-3)
        conf = np.full((48, 64), 1, np.uint8)
        w_conf = view_weights(
            np.full((48, 64), 1.0, np.float32), K, mode="quality", confidence=conf
        )
        np.testing.assert_allclose(w_conf[inner], cos[inner] * 2 / 3, atol=1e-3)

    def test_quality_weights_agree_across_backends(self):
        cfg = FusionConfig(voxel_size_m=0.02, weight_mode="quality")
        vn = Volume(cfg, device="cpu", backend="numba")
        vt = Volume(cfg, device="cpu", backend="torch")
        for v in (vn, vt):
            v.integrate(plane_frame(1.5))
        dn, dt = dense(vn), dense(vt)
        common = dn.keys() & dt.keys()
        assert len(common) > 0.99 * len(dn)
        a = np.array([dn[k] for k in common])
        b = np.array([dt[k] for k in common])
        assert np.mean(np.abs(a - b) > 1e-3) < 0.002  # rounding at pixel edges
        assert 0.4 < a[:, 1].max() < 0.5  # (1 m / 1.5 m)^2


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_a_pooled_channel_s_spare_blocks_cost_no_memory():
    """A volume doubles its block capacity as it grows; a pooled channel's voxel slots of
    blocks not yet in use must stay untouched zero pages (marked -1 were 34 MB of two
    channels' slots at RedKitchen's last doubling at 2 cm; calloc'd, they were cleared page
    by page in a test worker whose heap it reused), and blocks that come into use read as
    unsampled."""
    from insitu.fusion.channels import Channel

    def resident_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    ch = Channel(ChannelSpec("feature", 8, pooled=True), 512, torch.device("cpu"))
    before = resident_mb()
    ch.reserve_blocks(16384, 0)  # 33.5 MB of slots
    assert resident_mb() - before < 8
    ch.blocks_added(0, 10)
    flat = torch.arange(0, 10 * 512, 97)
    assert (ch.rows_for(flat) == -1).all()
