// One transformer encoder layer with the math of PyTorch's nn.TransformerEncoderLayer (dropout off):
//   post-norm (norm_first = false): x = LN1(x + SA(x));  x = LN2(x + FF(x))
//   pre-norm  (norm_first = true):  x = x + SA(LN1(x));  x = x + FF(LN2(x))
// with FF(x) = linear2(act(linear1(x))). Parameter names follow that module's state_dict.
#pragma once

#include <algorithm>
#include <string>

#include "r2diff/ops/activation.hpp"
#include "r2diff/ops/attention.hpp"
#include "r2diff/ops/layer_norm.hpp"

namespace r2diff::ops {

struct TransformerLayerShape {
  Index dim = 128;
  Index heads = 4;
  Index feedforward = 1024;
  bool norm_first = false;
  double eps = 1e-5;
  Activation activation = Activation::kGelu;
};

template <typename T>
struct TransformerEncoderLayer {
  TransformerLayerShape shape;
  SelfAttention<T> self_attn;
  Linear<T> linear1, linear2;
  LayerNorm<T> norm1, norm2;

  static TransformerEncoderLayer load(const SafetensorsFile& file, const std::string& prefix,
                                      const TransformerLayerShape& shape) {
    TransformerEncoderLayer layer;
    layer.shape = shape;
    layer.self_attn = SelfAttention<T>::load(file, join(prefix, "self_attn"), shape.dim, shape.heads);
    layer.linear1 = Linear<T>::load(file, join(prefix, "linear1"), shape.dim, shape.feedforward);
    layer.linear2 = Linear<T>::load(file, join(prefix, "linear2"), shape.feedforward, shape.dim);
    layer.norm1 = LayerNorm<T>::load(file, join(prefix, "norm1"), shape.dim, shape.eps);
    layer.norm2 = LayerNorm<T>::load(file, join(prefix, "norm2"), shape.dim, shape.eps);
    return layer;
  }

  Index workspace_size(Index batch, Index length) const {
    const Index rows = batch * length;
    return rows * shape.dim + std::max(self_attn.workspace_size(batch, length), rows * shape.feedforward);
  }

  // x: (batch * length) x dim, updated in place. The residual adds happen in the epilogues of the
  // out-projection and of linear2, the activation in that of linear1.
  void operator()(T* x, Index batch, Index length, T* workspace) const {
    const Index rows = batch * length;
    T* normed = workspace;                  // rows x dim
    T* scratch = normed + rows * shape.dim;  // attention scratch, or the rows x feedforward hidden layer
    const Epilogue add{std::nullopt, true, std::nullopt};
    if (shape.norm_first) {
      norm1(x, rows, normed);
      self_attn(normed, batch, length, x, scratch, add);
      norm2(x, rows, normed);
      feedforward(normed, rows, x, scratch, add);
    } else {
      self_attn(x, batch, length, x, scratch, add);
      norm1(x, rows, x);
      feedforward(x, rows, x, scratch, add);
      norm2(x, rows, x);
    }
  }

 private:
  // y = FF(x), or y += FF(x) with an accumulating epilogue; y may be x only then (linear2 reads hidden).
  void feedforward(const T* x, Index rows, T* y, T* hidden, const Epilogue& output) const {
    linear1(x, rows, hidden, Epilogue{shape.activation, false, std::nullopt});
    linear2(hidden, rows, y, output);
  }
};

}  // namespace r2diff::ops
