// Every malformed model file (tests/golden/make_malformed_models.py) raises r2diff::Error with a message
// that names the problem; none crashes or reads out of bounds (the sanitizer build runs this too).
#include <gtest/gtest.h>

#include <string>

#include "r2diff/model.hpp"

namespace r2diff {
namespace {

struct Case {
  const char* file;
  const char* message;  // a part of the error message the user must see
};

class MalformedModelFile : public ::testing::TestWithParam<Case> {};

TEST_P(MalformedModelFile, RaisesNamedError) {
  const Case& c = GetParam();
  const std::string path = std::string(R2DIFF_GOLDEN_DIR) + "/malformed/" + c.file + ".safetensors";
  try {
    Model<float> model(path);
    FAIL() << c.file << ": loaded without error";
  } catch (const Error& error) {
    const std::string message = error.what();
    std::printf("  %-22s -> %s\n", c.file, message.c_str());
    EXPECT_NE(message.find(c.message), std::string::npos) << "message: " << message;
  }
}

INSTANTIATE_TEST_SUITE_P(
    Fixtures, MalformedModelFile,
    ::testing::Values(Case{"truncated", "truncated"}, Case{"header_past_end", "runs past the end of the file"},
                      Case{"header_over_cap", "exceeds the cap"}, Case{"invalid_json", "not valid JSON"},
                      Case{"overlapping_tensors", "overlap"}, Case{"wrong_dtype", "dtype I32"},
                      Case{"missing_tensor", "missing tensor 'denoiser."}, Case{"wrong_shape", "has shape"},
                      Case{"nan_weight", "non-finite value"}, Case{"wrong_format_version", "format_version 2"},
                      Case{"wrong_metadata_type", "schedule.refine_step' has the wrong type"},
                      Case{"float_integer_config", "field 'num_layers' has the wrong type (an integer is expected)"},
                      Case{"fractional_metadata_integer",
                           "schedule.refine_step' has the wrong type (an integer is expected)"},
                      Case{"unknown_rotation", "rotation_6d must be 'columns' or 'rows', got 'quaternion'"},
                      Case{"wrong_noise_spectrum", "noise_spectrum needs one scale per term of the motion basis"},
                      Case{"unknown_config_field", "unknown field 'motion_wavelets'"},
                      Case{"unknown_basis_kind", "motion_basis_kind must be 'dct' or 'bspline', got 'wavelet'"},
                      Case{"too_few_bsplines", "a bspline motion basis needs motion_basis > 3"},
                      Case{"too_many_correction_terms", "correction_terms must lie in 0..motion_length, got 7"},
                      Case{"unknown_motion_point", "motion'.point is 'fingertips', expected 'mocap' or 'hand'"},
                      Case{"unknown_motion_field", "metadata field 'motion' has an unknown field 'a'"},
                      Case{"motion_without_point", "metadata field 'motion' lacks its field 'point'"},
                      Case{"unknown_retrieval_field", "metadata field 'retrieval' has an unknown field 'neighbors'"},
                      Case{"unknown_retrieval_rule", "retrieval.rule 'dtw' is not known"},
                      Case{"too_many_neighbours", "retrieval.neighbours 9 outside 1..J = 8"},
                      Case{"pool_not_dividing", "retrieval.pool 5 does not divide the feature map size 32"},
                      Case{"missing_pooled_maps", "missing tensor 'retrieval.maps'"},
                      Case{"missing_selftest_neighbours", "selftest.neighbours must list the 3 entries"},
                      Case{"zero_pixel_std", "tensor 'retrieval.pixel_std' holds 0.000000 at element 5, a standard deviation must be positive"},
                      Case{"nan_pixel_code", "tensor 'retrieval.pixel_codes' holds a non-finite value at element 7"},
                      Case{"missing_pixel_mean", "missing tensor 'retrieval.mean'"},
                      Case{"pixel_pool_of_other_cells", "tensor 'retrieval.pixel_codes' has shape [8, 16, 16, 4], expected [8, 8, 8, 4]"},
                      Case{"selftest_of_other_rule", "the self-test retrieves by 'feature-map-mean', the file's retrieval.rule by 'pixels-mean'"},
                      Case{"failed_selftest", "self-test failed"}),
    [](const ::testing::TestParamInfo<Case>& param_info) { return std::string(param_info.param.file); });

TEST(ModelFile, MissingFileIsNamed) {
  try {
    Model<float> model("/nonexistent/model.safetensors");
    FAIL() << "loaded a file that does not exist";
  } catch (const Error& error) {
    EXPECT_NE(std::string(error.what()).find("/nonexistent/model.safetensors"), std::string::npos);
  }
}

}  // namespace
}  // namespace r2diff
