//! The training loss (SPEC §6.2): binary cross-entropy on logits with a positive-class weight,
//! in the numerically stable form (candle's `binary_cross_entropy_with_logit` has no weight
//! and overflows for large |x|).

use candle_core::{Result, Tensor};

/// Mean over nodes of `−[w·y·log σ(x) + (1 − y)·log(1 − σ(x))]`, computed as
/// `(1 − y)·x + (1 + (w − 1)·y)·(log(1 + e^{−|x|}) + max(−x, 0))` (PyTorch's
/// `BCEWithLogitsLoss(pos_weight = w)`), finite for any logit. `targets` are 0/1.
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor, pos_weight: f64) -> Result<Tensor> {
    let y = targets.to_dtype(logits.dtype())?;
    let weight = ((&y * (pos_weight - 1.0))? + 1.0)?;
    weighted(logits, &y, &weight)
}

/// [`bce_with_logits`] with a weight of its own for each occupied node: `pos_weights[i]` is
/// node i's `w` (read only where its target is 1), e.g. pos_weight times its class's weight.
pub fn bce_with_logits_per_node(logits: &Tensor, targets: &Tensor, pos_weights: &Tensor) -> Result<Tensor> {
    let y = targets.to_dtype(logits.dtype())?;
    let weight = ((&y * (pos_weights.to_dtype(logits.dtype())? - 1.0)?)? + 1.0)?;
    weighted(logits, &y, &weight)
}

/// The stable form, given each node's factor `1 + (w − 1)·y` of its log term.
fn weighted(logits: &Tensor, y: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let softplus_neg_abs = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    let log_term = (softplus_neg_abs + logits.neg()?.relu()?)?;
    let negative = ((y.neg()? + 1.0)? * logits)?;
    (negative + (weight * log_term)?)?.mean_all()
}

/// `N_unoccupied / N_occupied` of a training split (SPEC §6.2), 1 when there are no positives.
pub fn pos_weight(occupied: u64, unoccupied: u64) -> f64 {
    if occupied == 0 {
        1.0
    } else {
        unoccupied as f64 / occupied as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn reference(x: f64, y: f64, w: f64) -> f64 {
        let sigmoid = 1.0 / (1.0 + (-x).exp());
        -(w * y * sigmoid.ln() + (1.0 - y) * (1.0 - sigmoid).ln())
    }

    #[test]
    fn matches_the_definition_and_stays_finite() {
        let xs = [-3.0, -0.5, 0.0, 0.7, 4.0];
        let ys = [0.0, 1.0, 1.0, 0.0, 1.0];
        let x = Tensor::new(&xs, &Device::Cpu).unwrap();
        let y = Tensor::new(&ys, &Device::Cpu).unwrap();
        let got = bce_with_logits(&x, &y, 2.5).unwrap().to_scalar::<f64>().unwrap();
        let want: f64 = xs.iter().zip(&ys).map(|(x, y)| reference(*x, *y, 2.5)).sum::<f64>() / 5.0;
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // huge logits: the naive form gives inf or NaN, this one the limit
        let x = Tensor::new(&[1000.0f64, -1000.0], &Device::Cpu).unwrap();
        let y = Tensor::new(&[0.0f64, 1.0], &Device::Cpu).unwrap();
        let got = bce_with_logits(&x, &y, 3.0).unwrap().to_scalar::<f64>().unwrap();
        assert!((got - (1000.0 + 3.0 * 1000.0) / 2.0).abs() < 1e-9, "{got}");
        assert_eq!(pos_weight(0, 10), 1.0);
        assert!((pos_weight(382, 618) - 618.0 / 382.0).abs() < 1e-12);
    }

    #[test]
    fn per_node_weights_weigh_only_the_occupied_nodes() {
        let xs = [-3.0, -0.5, 0.0, 0.7, 4.0];
        let ys = [0.0, 1.0, 1.0, 0.0, 1.0];
        // the weights of unoccupied nodes are never read
        let ws = [100.0, 2.0, 6.0, -7.0, 1.5];
        let t = |v: &[f64]| Tensor::new(v, &Device::Cpu).unwrap();
        let got = bce_with_logits_per_node(&t(&xs), &t(&ys), &t(&ws)).unwrap().to_scalar::<f64>().unwrap();
        let want: f64 = (0..5).map(|i| reference(xs[i], ys[i], ws[i])).sum::<f64>() / 5.0;
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        let same = bce_with_logits_per_node(&t(&xs), &t(&ys), &t(&[2.5; 5])).unwrap().to_scalar::<f64>().unwrap();
        let scalar = bce_with_logits(&t(&xs), &t(&ys), 2.5).unwrap().to_scalar::<f64>().unwrap();
        assert!((same - scalar).abs() < 1e-15);
    }

    #[test]
    fn gradient_is_the_weighted_residual() {
        // dL/dx = ((1 − y) − (1 + (w − 1) y) σ(−x)) / n
        let (xs, ys, w) = ([-2.0f64, 0.3, 1.5], [1.0f64, 0.0, 1.0], 1.7);
        let x = Var::new(&xs, &Device::Cpu).unwrap();
        let y = Tensor::new(&ys, &Device::Cpu).unwrap();
        let g = bce_with_logits(x.as_tensor(), &y, w).unwrap().backward().unwrap();
        let got = g.get(x.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        for ((gx, x), y) in got.iter().zip(xs).zip(ys) {
            let s = 1.0 / (1.0 + x.exp());
            let want = ((1.0 - y) - (1.0 + (w - 1.0) * y) * s) / 3.0;
            assert!((gx - want).abs() < 1e-12, "{gx} vs {want}");
        }
    }
}
