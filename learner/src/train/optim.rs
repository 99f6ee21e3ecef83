//! Adam with its moments in our own tensors (tch's optimiser cannot save its
//! state, and a resumed run must continue exactly), and global gradient-norm
//! clipping. The arithmetic is PyTorch's `torch.optim.Adam` (no weight decay,
//! no amsgrad).

use tch::{Kind, Tensor};

/// Why saved optimizer state does not fit the parameters.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OptimStateError {
    /// A moment tensor is missing.
    #[error("optimizer state lacks `{key}`")]
    Missing {
        /// Its key, `m.<param>` or `v.<param>`.
        key: String,
    },
    /// A moment tensor has another shape than its parameter.
    #[error("optimizer tensor `{key}` has shape {given:?}, expected {expected:?}")]
    Shape {
        /// Its key.
        key: String,
        /// Its shape.
        given: Vec<i64>,
        /// The parameter's.
        expected: Vec<i64>,
    },
}

/// Which moments a step updates.
#[derive(Debug, Clone, Copy)]
enum Moments {
    /// Every parameter's, on the flat buffers.
    All,
    /// One parameter's views.
    Param(usize),
}

/// Adam's state for a list of parameters, in a fixed order.
///
/// The moments of all parameters live in one flat buffer each (`m[i]`,
/// `v[i]` are views into it), so a step over every parameter is a handful
/// of calls on the whole buffer rather than a handful per parameter; each
/// element sees the same arithmetic either way.
#[derive(Debug)]
pub struct Adam {
    /// The parameters, as the model's variables (sorted by name).
    params: Vec<(String, Tensor)>,
    /// First moments, one per parameter: views into `m_flat`.
    m: Vec<Tensor>,
    /// Second moments, one per parameter: views into `v_flat`.
    v: Vec<Tensor>,
    m_flat: Tensor,
    v_flat: Tensor,
    /// Steps taken.
    step: i64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam over `params` (name, variable), zero moments.
    pub fn new(mut params: Vec<(String, Tensor)>, lr: f64, eps: f64) -> Adam {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let total: i64 = params.iter().map(|(_, p)| p.numel() as i64).sum();
        let device = params.first().map_or(tch::Device::Cpu, |(_, p)| p.device());
        let flat = || Tensor::zeros([total], (Kind::Float, device));
        let (m_flat, v_flat) = (flat(), flat());
        let views = |buffer: &Tensor| -> Vec<Tensor> {
            let mut offset = 0;
            params
                .iter()
                .map(|(_, p)| {
                    let n = p.numel() as i64;
                    let view = buffer.narrow(0, offset, n).view(p.size().as_slice());
                    offset += n;
                    view
                })
                .collect()
        };
        Adam {
            m: views(&m_flat),
            v: views(&v_flat),
            m_flat,
            v_flat,
            params,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
        }
    }

    /// Sets the learning rate of the following steps (schedules).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.lr = lr;
    }

    /// The learning rate of the next step.
    pub fn learning_rate(&self) -> f64 {
        self.lr
    }

    /// Steps taken so far.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// Zeroes every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// Scales the gradients so their global L2 norm is at most `max_norm`
    /// (as `torch.nn.utils.clip_grad_norm_`); returns the norm before.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(Tensor::defined)
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let total = tch::no_grad(|| {
            let squares: Vec<Tensor> = grads.iter().map(|g| g.square().sum(Kind::Float)).collect();
            Tensor::stack(&squares, 0).sum(Kind::Float).sqrt()
        });
        let total = f64::try_from(total).unwrap_or(f64::NAN);
        let coef = max_norm / (total + 1e-6);
        if coef < 1.0 {
            tch::no_grad(|| {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(coef);
                }
            });
        }
        total
    }

    /// One Adam step on the current gradients.
    pub fn step(&mut self) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).collect();
        tch::no_grad(|| {
            if grads.iter().all(Tensor::defined) {
                // Every parameter at once, on the flat buffers.
                let flat: Vec<Tensor> = grads.iter().map(|g| g.reshape([-1])).collect();
                let update = self.moments_update(Moments::All, &Tensor::cat(&flat, 0), bc1, bc2);
                let mut offset = 0;
                for (_, p) in &mut self.params {
                    let n = p.numel() as i64;
                    let _ = p.g_sub_(&update.narrow(0, offset, n).view(p.size().as_slice()));
                    offset += n;
                }
                return;
            }
            for (i, g) in grads.iter().enumerate() {
                if !g.defined() {
                    continue;
                }
                let update = self.moments_update(Moments::Param(i), g, bc1, bc2);
                let _ = self.params[i].1.g_sub_(&update);
            }
        });
    }

    /// Adam's moment update for gradient `g` of `target` — every
    /// parameter at once on the flat buffers (`g` every gradient
    /// concatenated, in order), or one parameter's views — and the amount
    /// to subtract from it.
    fn moments_update(&mut self, target: Moments, g: &Tensor, bc1: f64, bc2: f64) -> Tensor {
        let (beta1, beta2, eps, lr) = (self.beta1, self.beta2, self.eps, self.lr);
        let (m, v) = match target {
            Moments::All => (&mut self.m_flat, &mut self.v_flat),
            Moments::Param(i) => (&mut self.m[i], &mut self.v[i]),
        };
        let _ = m.g_mul_scalar_(beta1).g_add_(&(g * (1.0 - beta1)));
        let _ = v.g_mul_scalar_(beta2).g_add_(&(g.square() * (1.0 - beta2)));
        let denom = v.sqrt() / bc2.sqrt() + eps;
        (&*m / denom) * (lr / bc1)
    }

    /// The moments as named tensors (`m.<param>`, `v.<param>`), for a
    /// checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("m.{name}"), self.m[i].shallow_clone()));
            out.push((format!("v.{name}"), self.v[i].shallow_clone()));
        }
        out
    }

    /// Restores moments and step count; refuses missing or misshapen tensors.
    pub fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        step: i64,
    ) -> Result<(), OptimStateError> {
        let find = |key: &str| tensors.iter().find(|(n, _)| n == key).map(|(_, t)| t);
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let Some(t) = find(&key) else {
                    return Err(OptimStateError::Missing { key });
                };
                if t.size() != p.size() {
                    return Err(OptimStateError::Shape {
                        key,
                        given: t.size(),
                        expected: p.size(),
                    });
                }
                // Into the view, so the flat buffer holds it.
                tch::no_grad(|| slot.copy_(&t.to_kind(Kind::Float).to_device(p.device())));
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// Two Adam steps on f(x) = x² from x = 1 with lr 0.1, by hand:
    /// step 1: g = 2, m = 0.2, v = 0.004, m̂ = 2, v̂ = 4 → x = 1 − 0.1·2/(2+ε) ≈ 0.9
    /// step 2: g = 1.8, m = 0.18 + 0.18 = 0.36, v = 0.003996 + 0.00324 = 0.007236,
    ///         m̂ = 0.36/0.19, v̂ = 0.007236/0.001999 → x ≈ 0.9 − 0.1·(1.8947/1.9026)
    #[test]
    fn adam_matches_hand_worked_steps() {
        let x = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("x".into(), x.shallow_clone())], 0.1, 1e-8);
        for _ in 0..2 {
            opt.zero_grad();
            x.square().sum(Kind::Float).backward();
            opt.step();
        }
        let m_hat = 0.36 / 0.19;
        let v_hat = (0.999f64 * 0.004 + 0.001 * 1.8 * 1.8) / (1.0 - 0.999f64.powi(2));
        let expect = 0.9 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        let got = f64::try_from(x.detach()).unwrap();
        assert!((got - expect).abs() < 1e-5, "{got} vs {expect}");
        assert_eq!(opt.steps(), 2);
    }

    /// The flat step (every gradient defined) and the per-parameter step (one
    /// missing) give every parameter the same values bit for bit, and the
    /// moments saved are each parameter's.
    #[test]
    fn the_flat_step_is_the_per_parameter_step() {
        let run = |with_unused: bool| {
            tch::manual_seed(11);
            let a = Tensor::randn([3, 4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let b = Tensor::randn([5], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let unused = Tensor::randn([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let mut params = vec![
                ("a".to_owned(), a.shallow_clone()),
                ("b".to_owned(), b.shallow_clone()),
            ];
            if with_unused {
                params.push(("c".to_owned(), unused.shallow_clone()));
            }
            let mut opt = Adam::new(params, 0.01, 1e-5);
            for _ in 0..3 {
                opt.zero_grad();
                ((&a * &a).sum(Kind::Float) + (&b * 3.0).sin().sum(Kind::Float)).backward();
                opt.step();
            }
            let state: Vec<Vec<f32>> = opt
                .state_tensors()
                .iter()
                .filter(|(n, _)| !n.ends_with(".c"))
                .map(|(_, t)| Vec::try_from(t.flatten(0, -1)).unwrap())
                .collect();
            (a.detach(), b.detach(), state)
        };
        let (a1, b1, s1) = run(false);
        let (a2, b2, s2) = run(true);
        assert!(a1.equal(&a2) && b1.equal(&b2));
        assert_eq!(s1, s2);
    }

    #[test]
    fn gradient_norm_is_clipped() {
        let a = Tensor::from_slice(&[3.0f32]).set_requires_grad(true);
        let b = Tensor::from_slice(&[4.0f32]).set_requires_grad(true);
        let mut opt = Adam::new(
            vec![
                ("a".into(), a.shallow_clone()),
                ("b".into(), b.shallow_clone()),
            ],
            0.1,
            1e-8,
        );
        // Gradients (3, 4): norm 5, clipped to 0.5 → (0.3, 0.4).
        ((&a * &a + &b * &b) * 0.5).sum(Kind::Float).backward();
        let norm = opt.clip_grad_norm(0.5);
        assert!((norm - 5.0).abs() < 1e-6);
        assert!((f64::try_from(a.grad()).unwrap() - 0.3).abs() < 1e-5);
        assert!((f64::try_from(b.grad()).unwrap() - 0.4).abs() < 1e-5);
    }

    #[test]
    fn state_round_trips() {
        let x = Tensor::ones([2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt = Adam::new(vec![("x".into(), x.shallow_clone())], 0.1, 1e-8);
        x.sum(Kind::Float).backward();
        opt.step();
        let saved = opt.state_tensors();
        let y = Tensor::ones([2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut other = Adam::new(vec![("x".into(), y.shallow_clone())], 0.1, 1e-8);
        other.load_state(&saved, opt.steps()).unwrap();
        assert_eq!(other.steps(), 1);
        assert!(
            other.state_tensors()[0]
                .1
                .allclose(&saved[0].1, 0.0, 0.0, false)
        );
        // Moments load onto their parameter's device, whatever the file's
        // (CPU tensors in a checkpoint).
        let mut devices = vec![Device::Cpu];
        if tch::Cuda::is_available() {
            devices.push(Device::Cuda(0));
        }
        for device in devices {
            let p = Tensor::ones([2, 2], (Kind::Float, device)).set_requires_grad(true);
            let mut there = Adam::new(vec![("x".into(), p)], 0.1, 1e-8);
            let cpu: Vec<(String, Tensor)> = saved
                .iter()
                .map(|(n, t)| (n.clone(), t.to_device(Device::Cpu)))
                .collect();
            there.load_state(&cpu, 1).unwrap();
            for (name, t) in there.state_tensors() {
                assert_eq!(t.device(), device, "{name}");
            }
        }
        let z = Tensor::ones([3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut wrong = Adam::new(vec![("x".into(), z)], 0.1, 1e-8);
        let e = wrong.load_state(&saved, 1).unwrap_err();
        assert!(matches!(e, OptimStateError::Shape { .. }), "{e}");
        assert!(e.to_string().contains("shape"), "{e}");
    }
}
