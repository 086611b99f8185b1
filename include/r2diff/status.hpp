// What the hot path reports instead of throwing: the outcome of one prediction.
#pragma once

namespace r2diff {

enum class Status {
  kOk = 0,
  kWrongImageSize,     // the image is not the size the model file was exported for
  kNonFinitePixel,     // a NaN or inf in the colour or depth image
  kDepthOutOfRange,    // a depth outside the predictor's accepted range (metres)
  kInvalidArgument,    // a null buffer, or an option outside what the model supports
  kUnsupportedImageFormat,  // (OpenCV adapter) colour not 8-bit 3-channel, depth neither 16-bit mm nor float m
  kAspectMismatch,          // (OpenCV adapter) the frame's aspect is not the stored image's
};

inline const char* to_string(Status status) {
  switch (status) {
    case Status::kOk: return "ok";
    case Status::kWrongImageSize: return "image size differs from the model's";
    case Status::kNonFinitePixel: return "image holds a NaN or inf";
    case Status::kDepthOutOfRange: return "depth outside the accepted range";
    case Status::kInvalidArgument: return "invalid argument";
    case Status::kUnsupportedImageFormat: return "colour must be 8-bit 3-channel, depth 16-bit millimetres or float metres";
    case Status::kAspectMismatch: return "image aspect differs from the model's (square) image";
  }
  return "unknown status";
}

}  // namespace r2diff
