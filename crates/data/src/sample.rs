//! The processed sample the model and the supervision consume (spec §1.4 "Returned dict").

use cfi2p_geometry::frames::{Camera, Perturbed};
use cfi2p_geometry::{PinholeCamera, Rigid3};
use nalgebra::{Matrix3, Matrix4};

use crate::perturb::ReferencePerturbation;

/// Which dataset a sample comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DatasetKind {
    KittiOdometry,
    NuScenes,
    Synthetic,
}

/// Where a sample comes from: dataset, sequence (KITTI `"09"`) or scene, frame index, camera
/// (`"P2"`, `"CAM_FRONT"`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SampleId {
    pub dataset: DatasetKind,
    pub sequence: String,
    pub frame: usize,
    pub camera: String,
}

/// One image / point-cloud pair after the reference processing.
///
/// Frames: *camera* is the (rectified) frame of the camera that took `img`, x right, y down,
/// z forward; *perturbed* is the camera frame moved by the random rigid perturbation. The cloud
/// and the nodes are in the perturbed frame; `gt_pose` maps them back (`p_cam = gt_pose·p`).
/// Projections, depths and the in-picture mask are computed in the camera frame before the
/// perturbation, at 1/4 scale (pixel centres at integer coordinates, `x` column, `y` row).
///
/// Dimensions: `N` points (40960), `M` nodes (1280), `H×W` image (160×512 KITTI), `Hc×Wc` the
/// 1/4-scale grid (40×128).
#[derive(Debug, Clone)]
pub struct Sample {
    pub id: SampleId,
    /// The seed of the draws that produced the sample; `None` for injected draws.
    pub seed: Option<u64>,
    /// `[3, H, W]` RGB in [0, 1] (reference `img`).
    pub img: Vec<f32>,
    pub img_height: usize,
    pub img_width: usize,
    /// The 1/4-scale grid the projections and the mask refer to, `Hc×Wc`.
    pub grid_height: usize,
    pub grid_width: usize,
    /// `[N, 3]` points, perturbed frame (reference `pc`, stored there as `[3, N]`).
    pub pcd_points: Vec<[f32; 3]>,
    /// `[M, 3]` nodes in FPS order, perturbed frame: the first 256 are the point proxies
    /// (reference `node`).
    pub pcd_nodes: Vec<[f32; 3]>,
    /// `[N]` index of each point's nearest node (reference `pt2node`).
    pub pcd_node_indices: Vec<u32>,
    /// `[N]` rounded (half to even) 1/4-scale projection `(x, y)`; arbitrary for points outside
    /// the picture (reference `point_xy`).
    pub pcd_pixels: Vec<[i64; 2]>,
    /// `[N]` float 1/4-scale projection `(u, v)` (reference `point_xy_float`).
    pub pcd_pixels_float: Vec<[f32; 2]>,
    /// `[N]` camera-frame depth z (reference `point_z`).
    pub pcd_depths: Vec<f32>,
    /// `[N]` in-picture mask: rounded pixel inside the `Hc×Wc` grid and z > 0 (reference
    /// `pc_mask`).
    pub pcd_masks: Vec<bool>,
    /// Intrinsics of the 1/4-scale grid (float32 values, as the reference's `K`).
    pub intrinsics: PinholeCamera,
    /// The same as the reference's float32 `K` `[3, 3]`.
    pub intrinsics_f32: Matrix3<f32>,
    /// Ground-truth pose, perturbed → camera: the exact inverse of the float32 `P_rand`.
    pub gt_pose: Rigid3<Perturbed, Camera>,
    /// The same as the reference's float32 `P = inv(P_rand)` `[4, 4]` (the model input).
    pub gt_pose_f32: Matrix4<f32>,
    /// The perturbation that was drawn (its draws and both matrices).
    pub perturbation: ReferencePerturbation,
}

impl Sample {
    /// Number of points `N`.
    pub fn num_points(&self) -> usize {
        self.pcd_points.len()
    }

    /// Number of nodes `M`.
    pub fn num_nodes(&self) -> usize {
        self.pcd_nodes.len()
    }

    /// Number of in-picture points.
    pub fn num_in_picture(&self) -> usize {
        self.pcd_masks.iter().filter(|&&m| m).count()
    }

    /// The same pair with its cloud and nodes moved rigidly by `moved` (old perturbed frame →
    /// new perturbed frame) and the ground truth composed to match, `gt_pose · moved⁻¹`. The
    /// camera-frame quantities (projections, depths, mask) and the point order stay as they
    /// are: the points are the same, only their coordinates change. Test-time refinement
    /// feeds the network the cloud moved by its own first estimate.
    pub fn with_cloud_moved(&self, moved: &Rigid3<Perturbed, Perturbed>) -> Sample {
        let gt_pose = self.gt_pose * moved.inverse();
        Sample {
            pcd_points: moved.transform_points_f32(&self.pcd_points),
            pcd_nodes: moved.transform_points_f32(&self.pcd_nodes),
            gt_pose,
            gt_pose_f32: gt_pose.to_matrix4().cast::<f32>(),
            ..self.clone()
        }
    }
}
