//! Seeded parameter initialisation: every random weight of the model comes from one ChaCha
//! stream derived from the config's seed, so the same config builds the same network on any
//! backend and under parallel tests (burn's own initialisers draw from a global RNG).

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub struct Seeder(ChaCha8Rng);

impl Seeder {
    pub fn new(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }

    pub fn next_seed(&mut self) -> u64 {
        self.0.random()
    }

    /// `U(-bound, bound)` values of the given shape.
    pub fn uniform<const D: usize>(&mut self, shape: [usize; D], bound: f64, device: &Device) -> Tensor<D> {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| self.0.random_range(-bound..=bound) as f32).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// Normal `N(0, std^2)` values (Box-Muller).
    pub fn normal<const D: usize>(&mut self, shape: [usize; D], std: f64, device: &Device) -> Tensor<D> {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| {
                let (u1, u2): (f64, f64) = (self.0.random_range(f64::EPSILON..1.0), self.0.random());
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
            })
            .collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// A linear layer with PyTorch's default bounds `1 / sqrt(d_in)`.
    pub fn linear(&mut self, d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
        self.reseed(LinearConfig::new(d_in, d_out).with_bias(bias).init(device))
    }

    /// Replaces a linear layer's weights with seeded ones.
    pub fn reseed(&mut self, mut l: Linear) -> Linear {
        let [d_in, d_out] = l.weight.dims();
        let device = l.weight.device();
        let bound = 1.0 / (d_in as f64).sqrt();
        l.weight = Param::from_tensor(self.uniform([d_in, d_out], bound, &device));
        if l.bias.is_some() {
            l.bias = Some(Param::from_tensor(self.uniform([d_out], bound, &device)));
        }
        l
    }
}
