//! [`Mlp`]s as [`HostNet`]s: the layer sizes, the parameters in the order the host net
//! reads them, and the host net over their host values — what every learner's and the
//! CVAE's host passes build their networks from.

use candle_core::Tensor;

use crate::host_mlp::{HostLayer, HostNet};
use crate::layers::Mlp;

/// `[input, out of each layer…]` of an MLP taking `input` values.
pub fn mlp_sizes(net: &Mlp, input: usize) -> Vec<usize> {
    std::iter::once(input)
        .chain(net.layers.iter().map(|l| l.weight.as_tensor().dims()[1]))
        .collect()
}

/// Every layer's weight and bias, net after net: the order [`host_net`] reads them in.
pub fn mlp_params<'a>(nets: &[&'a Mlp]) -> Vec<&'a Tensor> {
    nets.iter()
        .flat_map(|n| n.layers.iter())
        .flat_map(|l| [l.weight.as_tensor(), l.bias.as_tensor()])
        .collect()
}

/// The nets (one shape, one member each) as a host MLP over their parameters' host values
/// `params`, laid out as [`mlp_params`] lists them.
pub fn host_net<'a>(nets: &[&Mlp], sizes: &[usize], params: &[&'a [f32]]) -> HostNet<'a> {
    let depth = sizes.len() - 1;
    let at = |m: usize, l: usize| 2 * (m * depth + l);
    HostNet {
        sizes: sizes.to_vec(),
        members: nets.len(),
        act: nets[0].activation,
        layers: (0..depth)
            .map(|l| HostLayer {
                weight: (0..nets.len()).map(|m| params[at(m, l)]).collect(),
                bias: (0..nets.len()).map(|m| params[at(m, l) + 1]).collect(),
            })
            .collect(),
    }
}

/// Rows `[x | y]` of `x` `[n, dx]` and `y` `[n, dy]`.
pub fn cat_rows(x: &[f32], dx: usize, y: &[f32], dy: usize) -> Vec<f32> {
    let n = x.len() / dx;
    let mut out = Vec::with_capacity(n * (dx + dy));
    for i in 0..n {
        out.extend_from_slice(&x[i * dx..(i + 1) * dx]);
        out.extend_from_slice(&y[i * dy..(i + 1) * dy]);
    }
    out
}
