// The pinhole camera of the model file: (u, v) pixels of the stored image and camera depth z <-> world.
// Extrinsics map world to camera in OpenCV axes (x right, y down, z forward).
#pragma once

#include <Eigen/Core>

namespace r2diff {

struct Camera {
  Eigen::Matrix3d intrinsics = Eigen::Matrix3d::Identity();
  Eigen::Matrix4d world_to_camera = Eigen::Matrix4d::Identity();

  Eigen::Matrix3d rotation() const { return world_to_camera.topLeftCorner<3, 3>(); }
  Eigen::Vector3d translation() const { return world_to_camera.topRightCorner<3, 1>(); }

  // World point -> (u, v, z).
  Eigen::Vector3d project(const Eigen::Vector3d& world) const {
    const Eigen::Vector3d cam = rotation() * world + translation();
    const Eigen::Vector3d pixel = intrinsics * cam;
    return {pixel.x() / pixel.z(), pixel.y() / pixel.z(), cam.z()};
  }

  // (u, v, z) -> world point.
  Eigen::Vector3d unproject(double u, double v, double z) const {
    const Eigen::Vector3d ray = intrinsics.inverse() * Eigen::Vector3d(u, v, 1.0);
    const Eigen::Vector3d cam = ray * (z / ray.z());
    return rotation().transpose() * (cam - translation());
  }

  // A rotation expressed in the camera frame -> the world frame.
  Eigen::Matrix3d rotation_to_world(const Eigen::Matrix3d& in_camera) const {
    return rotation().transpose() * in_camera;
  }
};

}  // namespace r2diff
