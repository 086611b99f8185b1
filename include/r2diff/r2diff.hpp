// Umbrella header: everything a controller needs to load a model file and predict.
#pragma once

#include "r2diff/version.hpp"
#include "r2diff/error.hpp"
#include "r2diff/status.hpp"
#include "r2diff/motion_state.hpp"
#include "r2diff/camera.hpp"
#include "r2diff/rotation.hpp"
#include "r2diff/schedule.hpp"
#include "r2diff/model.hpp"
#include "r2diff/predictor.hpp"
